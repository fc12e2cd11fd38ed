"""Deterministic evaluation of a policy on a dataset split (the paper's testing phase)."""

from __future__ import annotations

import dataclasses
import gc
import platform
import time
from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from gridrl.envs import DEFAULT_ACTION_MODE, FrequencyControlEnv, check_action_mode, make_env
from gridrl.envs.frequency_env import observation_size
from gridrl.scenarios.dataset import label_mask

#: observation numbers one evaluation batch holds at most (104 rows of case4661's 19,058, 207 of activsg2000's
#: 9,634): the rollout keeps every field of the batch's rows (case4661's 500 test rows at batch 500 peaked 3.1 GB
#: above the process, at batch 100 0.8 GB; verdicts the same, figures within float32 rounding)
EVAL_BATCH_NUMBERS = 2_000_000


def hardware() -> str:
    """The CPU this process runs on, for decision-time reports."""
    name = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    name = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return f"{name}, {torch.get_num_threads()} torch threads, {platform.system()}"


def call_times_ms(fn, repeats: int, warmup: int = 5) -> np.ndarray:
    """(repeats,) wall times (ms) of ``fn()`` calls, after ``warmup`` untimed ones."""
    for _ in range(warmup):
        fn()
    times = np.empty(repeats)
    for i in range(repeats):
        start = time.perf_counter()
        fn()
        times[i] = time.perf_counter() - start
    return 1e3 * times


@torch.no_grad()
def decision_time_ms(policy, observation: torch.Tensor, repeats: int = 50) -> float:
    """Median wall time (ms) of one deterministic decision for a single observation (batch 1)."""
    from tensordict import TensorDict

    td = TensorDict({"observation": observation[:1]}, [1])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        return float(np.median(call_times_ms(lambda: policy(td.clone()), repeats)))


@torch.no_grad()
def evaluate_policy(
    policy, grid, problem, split: TensorDictBase, env_cfg, max_snapshots: int | None = None, batch_size: int = 500
) -> dict:
    """Run ``policy`` deterministically on the first ``max_snapshots`` of ``split``, ``batch_size`` rows at a time
    (fewer on a grid whose observation is large: ``EVAL_BATCH_NUMBERS``).

    Returns aggregate figures (``success_rate`` in [0, 1], unsolved counts w.r.t. frequency and
    flows, ``mean_return``, mean losses and eq. 23's loss difference against the benchmark) and
    per-snapshot arrays under ``"per_snapshot"``.
    """
    action_mode = env_cfg.get("action_mode", DEFAULT_ACTION_MODE)
    check_action_mode(policy, action_mode, where="env.action_mode")
    n = split.batch_size[0] if max_snapshots is None else min(max_snapshots, split.batch_size[0])
    obs_size = observation_size(grid)
    batch = max(1, min(batch_size, n, EVAL_BATCH_NUMBERS // obs_size))
    base = FrequencyControlEnv(
        grid,
        dataset=split[:n],
        batch_size=(batch,),
        max_steps=int(env_cfg.max_steps),
        freq_tolerance_hz=float(env_cfg.freq_tolerance_hz),
        sequential=True,
        problem=problem,
        action_mode=action_mode,
    )
    env = make_env(base, reward=dict(env_cfg.reward))
    per = {
        k: []
        for k in (
            "episode_reward",
            "episode_cost",
            "freq_ok",
            "flows_ok",
            "solved",
            "overflow_count",
            "loss_mw",
            "benchmark_loss_mw",
            "freq_dev_hz",
            "converged",
            "snapshot_index",
            "shed_mw",
        )
    }
    done_rows, rollout, final = 0, None, None
    tol = float(env_cfg.freq_tolerance_hz)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        while done_rows < n:
            base._cursor = done_rows  # episodes that end early are reset inside the rollout; realign
            rollout = env.rollout(int(env_cfg.max_steps), policy, break_when_any_done=False)
            take = min(batch, n - done_rows)
            sl = slice(0, take)
            # the state after the episode's last action, whether it ended early or not
            done = rollout["next", "done"].squeeze(-1)
            first_done = torch.where(
                done.any(-1), done.float().argmax(-1), torch.full(done.shape[:1], done.shape[-1] - 1)
            )
            final = rollout["next"][torch.arange(batch), first_done]
            per["episode_reward"].append(final["episode_reward"][sl, 0].numpy())
            per["episode_cost"].append(final["episode_cost"][sl, 0].numpy())
            per["freq_ok"].append(
                (final["freq_dev_hz"][sl, 0].abs() <= tol).numpy() & final["converged"][sl, 0].numpy()
            )
            per["flows_ok"].append((final["overflow_count"][sl, 0] == 0).numpy() & final["converged"][sl, 0].numpy())
            per["solved"].append(final["solved"][sl, 0].numpy())
            per["overflow_count"].append(final["overflow_count"][sl, 0].numpy())
            per["loss_mw"].append(final["loss_mw"][sl, 0].double().numpy())
            per["benchmark_loss_mw"].append(final["benchmark_loss_mw"][sl, 0].double().numpy())
            per["freq_dev_hz"].append(final["freq_dev_hz"][sl, 0].double().numpy())
            per["converged"].append(final["converged"][sl, 0].numpy())
            per["shed_mw"].append(final["shed_mw"][sl, 0].double().numpy())
            per["snapshot_index"].append(rollout[..., 0]["snapshot_index"][sl, 0].numpy())
            done_rows += take
    # TorchRL's done specs close over their env, so the env, its rows of the split and the last rollout's fields
    # are freed only by the cyclic collector, which in a long process (a greedy step evaluating 70 times) runs too
    # rarely: case4661's garbage from one 1,000-snapshot evaluation is 0.4 GB
    del env, base, rollout, final
    gc.collect()
    per = {k: np.concatenate(v) for k, v in per.items()}
    loss_diff_pct = 100.0 * (per["benchmark_loss_mw"] - per["loss_mw"]) / per["benchmark_loss_mw"]
    per["loss_diff_pct"] = loss_diff_pct
    return {
        "total_cases": int(n),
        "success_rate": float(per["solved"].mean()),
        "unsolved_frequency": int((~per["freq_ok"]).sum()),
        "unsolved_flows": int((~per["flows_ok"]).sum()),
        "mean_return": float(per["episode_reward"].mean()),
        "mean_cost": float(per["episode_cost"].mean()),
        "mean_loss_mw": float(per["loss_mw"].mean()),
        "mean_loss_diff_pct": float(loss_diff_pct[per["converged"]].mean()) if per["converged"].any() else float("nan"),
        "diverged": int((~per["converged"]).sum()),
        "per_snapshot": per,
    }


def reduction_share(loss: np.ndarray, bench_loss: np.ndarray, ref_loss: np.ndarray, mask: np.ndarray) -> float:
    """Loss reduction against the benchmark as a share of the reference's (the optimum or the
    oracle), summed over ``mask`` (snapshots where both are feasible)."""
    if not mask.any():
        return float("nan")
    ref_gain = (bench_loss - ref_loss)[mask].sum()
    return float((bench_loss - loss)[mask].sum() / ref_gain) if ref_gain > 0 else float("nan")


@dataclass(frozen=True)
class References:
    """The test split's reference labels (N,) each: the benchmark's loss, the oracle's feasibility and loss,
    and the AC-OPF optimum's when the split stores them (else None). ``*_ok`` is False, and the loss NaN,
    in the rows a label was not computed for; ``*_labelled`` says which those are; ``*_shed`` is the demand
    each label sheds, summed over the loads (MW; NaN where unlabelled)."""

    bench_loss: np.ndarray
    oracle_ok: np.ndarray
    oracle_loss: np.ndarray
    optimum_ok: np.ndarray | None
    optimum_loss: np.ndarray | None
    oracle_labelled: np.ndarray | None = None
    optimum_labelled: np.ndarray | None = None
    oracle_shed: np.ndarray | None = None
    optimum_shed: np.ndarray | None = None

    @classmethod
    def of(cls, test) -> References | None:
        """The references ``test`` stores; None for a split without oracle labels."""
        if "oracle" not in test.keys():
            return None
        has_optimum = "optimum" in test.keys()
        oracle_labelled = label_mask(test, "oracle")
        optimum_labelled = label_mask(test, "optimum") if has_optimum else None
        return cls(
            bench_loss=test["benchmark", "loss_mw"].numpy(),
            oracle_ok=test["oracle", "feasible"].numpy() & oracle_labelled,
            oracle_loss=test["oracle", "loss_mw"].numpy(),
            optimum_ok=test["optimum", "feasible"].numpy() & optimum_labelled if has_optimum else None,
            optimum_loss=test["optimum", "loss_mw"].numpy() if has_optimum else None,
            oracle_labelled=oracle_labelled,
            optimum_labelled=optimum_labelled,
            oracle_shed=test["oracle", "shed_mw"].numpy().sum(axis=1),
            optimum_shed=test["optimum", "shed_mw"].numpy().sum(axis=1) if has_optimum else None,
        )

    def subset(self, mask: np.ndarray) -> References:
        """The references of the snapshots ``mask`` (N,) selects."""
        pick = lambda a: None if a is None else a[mask]  # noqa: E731
        return References(**{f.name: pick(getattr(self, f.name)) for f in dataclasses.fields(self)})

    @property
    def has_optimum(self) -> bool:
        return self.optimum_ok is not None

    def shares(self, loss: np.ndarray, solved: np.ndarray) -> dict:
        """``optimum_share`` and ``oracle_share`` of a decision maker's per-snapshot losses, and with the optimum
        ``optimum_gap_pct``: the mean total-loss gap to it, 100 (loss - optimum) / optimum, over the snapshots
        both solve (the optimality gap learned-OPF work reports)."""
        out = {"oracle_share": reduction_share(loss, self.bench_loss, self.oracle_loss, solved & self.oracle_ok)}
        if self.has_optimum:
            both = solved & self.optimum_ok
            out["optimum_share"] = reduction_share(loss, self.bench_loss, self.optimum_loss, both)
            gap = 100.0 * (loss - self.optimum_loss) / self.optimum_loss
            out["optimum_gap_pct"] = float(gap[both].mean()) if both.any() else float("nan")
        return out

    def loss_diff_pct(self, loss: np.ndarray, ok: np.ndarray) -> np.ndarray:
        """Eq. 23 per snapshot: the loss reduction against the benchmark in % of its loss (NaN where not ``ok``)."""
        return np.where(ok, 100.0 * (self.bench_loss - loss) / self.bench_loss, np.nan)
