"""``make_*`` builders that the Hydra recipes wire together (networks, loss, env, collector, buffer)."""

from __future__ import annotations

import copy
import logging
import os
from dataclasses import dataclass

import numpy as np
import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import SoftUpdate

from gridrl.envs import FrequencyControlEnv, make_env
from gridrl.objectives import SACLagrangianLoss
from gridrl.training.projection import ObservationProjection

ACTIVATIONS = {"relu": nn.ReLU, "tanh": nn.Tanh, "elu": nn.ELU}

#: keys a transition needs for learning; the physical quantities stay out of the replay buffer
TRANSITION_KEYS = (
    "observation",
    "action",
    ("next", "observation"),
    ("next", "reward"),
    ("next", "cost"),
    ("next", "done"),
    ("next", "terminated"),
)
#: the DC state (``ActionConsequences.state`` of the raw observation) beside each observation, where a run's
#: critics or greedy step read the DC model: what they need of the grid survives the observation projection
DC_STATE_KEYS = ("dc_state", ("next", "dc_state"))


class NormalizedMLP(nn.Module):
    """An MLP whose first input (the observation) is standardised with fixed statistics.

    The statistics are buffers, so they travel with the state dict into checkpoints, exported
    policies and ``gridrl.deploy``. Later inputs (the action of a Q network) pass unchanged.
    ``features``: a module of the last input (the DC state) and the ones between whose output replaces the
    last input (a critic's ``ActionConsequences`` of the DC state and the action). It is held outside the
    module tree (no parameters, nothing to save): a loss's functional copies of the critic then leave it out of
    their parameters, so that an ensemble of critics called under ``vmap`` computes it once for all its members
    (case4661: one SAC update of the preset 184 -> 123 ms).
    """

    def __init__(self, mlp: nn.Module, obs_size: int, features: nn.Module | None = None):
        super().__init__()
        self.mlp = mlp
        self._features = (features,)  # a tuple: not a submodule (see above)
        self.register_buffer("obs_mean", torch.zeros(obs_size))
        self.register_buffer("obs_std", torch.ones(obs_size))

    @property
    def features(self) -> nn.Module | None:
        return self._features[0]

    def _apply(self, fn, recurse: bool = True):
        if self.features is not None:  # moves with the critic (.to(device), .float(), ...)
            self.features._apply(fn)
        return super()._apply(fn, recurse)

    def set_statistics(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        self.obs_mean.copy_(mean)
        self.obs_std.copy_(std)

    def forward(self, observation: torch.Tensor, *others: torch.Tensor) -> torch.Tensor:
        if self.features is not None:
            *others, state = others
            others = (*others, self.features(state, *others))
        return self.mlp((observation - self.obs_mean) / self.obs_std, *others)


def observation_statistics(observations: torch.Tensor, min_std: float = 1e-3) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-feature mean and std of (N, obs_size) observations; std floored at ``min_std`` so that
    features constant over the sample (slack-bus voltage, fixed flows) are not blown up."""
    observations = observations.double()
    return observations.mean(0).float(), observations.std(0).clamp_min(min_std).float()


def normalizers(module: nn.Module) -> list[NormalizedMLP]:
    return [m for m in module.modules() if isinstance(m, NormalizedMLP)]


class PolicyAverage:
    """Exponential moving average (Polyak averaging) of an actor's parameters.

    ``decay`` per gradient update (0.998: a window of about 500 updates). The averaged actor is the
    one evaluated and saved: late in training the live actor keeps chasing the critic's noise and
    its deterministic action jitters by a few percent of the reserves from one evaluation to the
    next, which decides success when the frequency band is narrow; the average does not.
    """

    def __init__(self, actor: nn.Module, decay: float):
        if not 0.0 <= decay < 1.0:
            raise ValueError(f"policy average decay must be in [0, 1), got {decay}")
        self.decay = float(decay)
        self.actor = copy.deepcopy(actor)
        self._live = list(actor.parameters())
        self._average = list(self.actor.parameters())
        for param in self._average:
            param.requires_grad_(False)

    @torch.no_grad()
    def update(self) -> None:
        torch._foreach_lerp_(self._average, self._live, 1.0 - self.decay)

    @torch.no_grad()
    def reset(self) -> None:
        """Start the average again from the live actor (after a warm start changed it)."""
        torch._foreach_copy_(self._average, self._live)


def _tanh_gaussian(net: nn.Module) -> ProbabilisticActor:
    module = TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"])
    return ProbabilisticActor(
        module,
        in_keys=["loc", "scale"],
        spec=None,
        distribution_class=TanhNormal,
        distribution_kwargs={"low": -1.0, "high": 1.0},
        return_log_prob=False,
        default_interaction_type="random",
    )


def after_projection(actor: ProbabilisticActor) -> ProbabilisticActor:
    """The same policy on projected observations: the layers of ``actor`` after its ``ObservationProjection``,
    sharing their parameters (training it trains ``actor``)."""
    layers = list(actor.module[0].module)
    if not isinstance(layers[0], ObservationProjection):
        raise ValueError("after_projection: the actor does not start with an ObservationProjection")
    return _tanh_gaussian(nn.Sequential(*layers[1:]))


def make_actor(
    obs_size: int, n_actions: int, hidden: list[int], activation: str = "relu", projection: int = 0
) -> ProbabilisticActor:
    """Tanh-Gaussian policy on ``observation``; actions in [-1, 1]^n_actions. ``projection`` > 0: the
    observation first passes a frozen ``ObservationProjection`` to that many features (its buffers come
    with the state dict)."""
    width = projection or obs_size
    layers = [
        NormalizedMLP(
            MLP(
                in_features=width,
                out_features=2 * n_actions,
                num_cells=list(hidden),
                activation_class=ACTIVATIONS[activation],
            ),
            width,
        ),
        NormalParamExtractor(scale_mapping="biased_softplus_1.0", scale_lb=1e-4),
    ]
    if projection:
        layers.insert(0, ObservationProjection(obs_size, projection))
    return _tanh_gaussian(nn.Sequential(*layers))


def make_qvalue(
    obs_size: int,
    n_actions: int,
    hidden: list[int],
    activation: str = "relu",
    out_key: str = "state_action_value",
    features: nn.Module | None = None,
) -> ValueOperator:
    """Q(observation, action); with ``features`` (``n_features`` wide) Q(observation, action, dc_state), the
    features of the DC state and the action appended."""
    net = MLP(
        in_features=obs_size + n_actions + (features.n_features if features is not None else 0),
        out_features=1,
        num_cells=list(hidden),
        activation_class=ACTIVATIONS[activation],
    )
    in_keys = ["observation", "action"] + ([DC_STATE_KEYS[0]] if features is not None else [])
    return ValueOperator(NormalizedMLP(net, obs_size, features), in_keys=in_keys, out_keys=[out_key])


def make_value(obs_size: int, hidden: list[int], activation: str = "relu") -> ValueOperator:
    net = MLP(in_features=obs_size, out_features=1, num_cells=list(hidden), activation_class=ACTIVATIONS[activation])
    return ValueOperator(NormalizedMLP(net, obs_size), in_keys=["observation"], out_keys=["state_value"])


def make_loss(
    algo,
    obs_size: int,
    n_actions: int,
    horizon: int,
    obs_stats: tuple[torch.Tensor, torch.Tensor] | None = None,
    projection: ObservationProjection | None = None,
    critic_features: nn.Module | None = None,
):
    """Actor, ``SACLagrangianLoss`` (lambda frozen at 0 for plain SAC) and its ``SoftUpdate``.

    obs_stats: (mean, std) that every network standardises its observation with (set before the
    loss copies the networks into its functional parameters, targets included). projection: the
    loss's networks learn on projected observations (what the replay buffer then holds, with
    ``obs_stats`` of the projected features); the returned actor is the projection followed by the
    loss's actor, sharing its parameters, so that it reads full observations. critic_features: a module
    (``gridrl.envs.features.ActionConsequences``) whose output of the DC state (``dc_state``, which the replay
    buffer then holds) and the action both critics get beside the observation and the action.
    """
    hidden, act = list(algo.hidden), algo.activation
    if projection is not None:
        obs_size = projection.n_components
    actor = make_actor(obs_size, n_actions, hidden, act)
    qvalue = make_qvalue(obs_size, n_actions, hidden, act, features=critic_features)
    cost_qvalue = make_qvalue(
        obs_size, n_actions, hidden, act, out_key="state_action_cost_value", features=critic_features
    )
    value = make_value(obs_size, hidden, act) if algo.value_network else None
    if obs_stats is not None:
        for net in (actor, qvalue, cost_qvalue, value):
            for norm in normalizers(net) if net is not None else ():
                norm.set_statistics(*obs_stats)
    with torch.no_grad():  # materialise lazy shapes
        from tensordict import TensorDict

        probe = TensorDict({"observation": torch.zeros(1, obs_size)}, [1])
        actor(probe)
    loss = SACLagrangianLoss(
        actor,
        qvalue,
        value,
        cost_limit=float(algo.cost_limit),
        cost_horizon=int(horizon),
        cost_qvalue_network=cost_qvalue,
        num_qvalue_nets=2,
        alpha_init=float(algo.alpha),
        fixed_alpha=bool(algo.fixed_alpha),
        target_entropy=-float(n_actions) if algo.target_entropy == "auto" else float(algo.target_entropy),
        lagrange_init=float(algo.lagrange_init) if algo.safe else 0.0,
        lagrange_updater=algo.lagrange_updater if algo.safe else "fixed",  # plain SAC: lambda stays 0
        lagrange_lr=float(algo.lagrange_lr) if algo.lagrange_lr is not None else None,
        cost_estimate=algo.cost_estimate,
        episode_cost_window=int(algo.get("episode_cost_window", 10)),
        lagrange_max=float(algo.lagrange_max) if algo.get("lagrange_max") is not None else None,
        delay_actor=False,
        delay_qvalue=True,
    )
    loss.make_value_estimator(gamma=float(algo.gamma))
    updater = SoftUpdate(loss, tau=float(algo.tau))
    if projection is not None:
        actor = _tanh_gaussian(nn.Sequential(projection, *actor.module[0].module))
    return actor, loss, updater


def make_train_env(grid, problem, env_cfg, dataset=None, seed: int = 0):
    base = FrequencyControlEnv(
        grid,
        dataset=dataset,
        batch_size=(int(env_cfg.batch_size),),
        max_steps=int(env_cfg.max_steps),
        freq_tolerance_hz=float(env_cfg.freq_tolerance_hz),
        seed=seed,
        problem=problem,
        action_mode=env_cfg.action_mode,
    )
    return make_env(base, reward=dict(env_cfg.reward))


#: ``collector.backend`` choices (conf/collector/<name>.yaml): one env in this process, ``num_workers``
#: env processes on this machine (TorchRL ``MultiSyncCollector``), or ``num_workers`` Ray actors
#: (TorchRL ``RayCollector``, synchronous: every batch holds all workers' frames)
COLLECTOR_BACKENDS = ("single", "multisync", "ray")


def worker_seed(seed: int, worker: int, start_frame: int = 0) -> int:
    """The seed of collector worker ``worker`` of a run seeded ``seed`` when it starts (or resumes) at
    env step ``start_frame``: distinct per worker, run and start, so a resumed run draws new snapshots."""
    return int(np.random.SeedSequence([seed, worker, start_frame]).generate_state(1)[0])


@dataclass
class WorkerEnvFactory:
    """Builds a collector worker's training env in the worker's own process (picklable: the grid, the
    env config and the dataset travel, the power-flow problem is built there): its snapshot stream
    and the process's torch RNG (the exploration noise) seeded with ``seed``."""

    grid: object
    env_cfg: object
    dataset: object
    seed: int

    def __call__(self):
        torch.manual_seed(self.seed)
        return make_train_env(self.grid, None, self.env_cfg, dataset=self.dataset, seed=self.seed)


def make_collector(
    env_fn,
    policy,
    collector_cfg,
    total_frames: int,
    init_random_frames: int,
    snapshot_state: dict | None = None,
    worker_env=None,
    seed: int = 0,
    start_frame: int = 0,
):
    """The collector that ``collector_cfg.backend`` names (``COLLECTOR_BACKENDS``).

    "single": a ``Collector`` on ``env_fn()`` in this process. "multisync" / "ray": ``num_workers``
    workers, worker ``i`` stepping ``worker_env(worker_seed(seed, i, start_frame))()`` (see ``WorkerEnvFactory``),
    on local processes (``MultiSyncCollector``) or Ray actors (``RayCollector``, on the cluster at
    ``collector.ray_address``, else ``RAY_ADDRESS``, else a local one started for the run, each actor
    reserving ``collector.cpus_per_worker`` CPUs); a batch holds ``frames_per_batch`` frames from all
    workers. snapshot_state: a ``FrequencyControlEnv.snapshot_state`` from a checkpoint, restored before
    the collector's first reset so that it draws the snapshots the interrupted run was about to use
    ("single" only: the workers of the others start new snapshot streams on resume).
    """
    # the policy reads only "observation": no InitTracker or other policy-side transforms to register
    per_batch = int(collector_cfg.frames_per_batch)
    common = dict(
        frames_per_batch=per_batch,
        total_frames=-(-total_frames // per_batch) * per_batch,  # whole batches, as the collector collects anyway
        init_random_frames=init_random_frames,
        device="cpu",
    )
    backend = collector_cfg.get("backend", "single")
    if backend == "single":
        env = env_fn()
        if snapshot_state is not None:
            env.base_env.load_snapshot_state(snapshot_state)
        return Collector(env, policy, auto_register_policy_transforms=False, **common)
    factories = [worker_env(worker_seed(seed, i, start_frame)) for i in range(int(collector_cfg.num_workers))]
    if backend == "multisync":
        return MultiSyncCollector(factories, policy, auto_register_policy_transforms=False, **common)
    from torchrl.collectors.distributed import RayCollector

    from gridrl.scenarios.executors import LOCAL_SYSTEM_CONFIG, resolve_ray_address

    address = resolve_ray_address(collector_cfg.get("ray_address"))
    cpus = int(collector_cfg.get("cpus_per_worker", 1))
    local_cpus = max(os.cpu_count() or 1, cpus * len(factories))
    collector = RayCollector(
        factories,
        policy,
        sync=True,
        collector_kwargs={"auto_register_policy_transforms": False},
        ray_init_config=dict(
            address="local" if address is None else address,
            num_cpus=local_cpus if address is None else None,
            _system_config=LOCAL_SYSTEM_CONFIG if address is None else None,
            include_dashboard=False,
            logging_level=logging.WARNING,
            log_to_driver=False,  # Ray prints each remote collector's multi-line repr; errors come back raised
        ),
        # torchrl logs every remote collector's full repr at INFO level
        remote_configs={
            "num_cpus": cpus,
            "runtime_env": {"env_vars": {"RL_LOGGING_LEVEL": os.environ.get("RL_LOGGING_LEVEL", "WARNING")}},
        },
        **common,
    )
    collector.update_policy_weights_()  # the workers start from this process's weights
    return collector


def make_replay_buffer(buffer_cfg, batch_size: int) -> TensorDictReplayBuffer:
    return TensorDictReplayBuffer(storage=LazyTensorStorage(int(buffer_cfg.size)), batch_size=int(batch_size))
