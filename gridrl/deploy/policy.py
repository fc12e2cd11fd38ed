"""Trained policies outside the training loop: loading with layout checks, a plain deterministic
module, and export (``torch.export`` program or TorchScript)."""

from __future__ import annotations

import functools
import hashlib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import torch
from threadpoolctl import ThreadpoolController
from torch import nn

from gridrl.envs import observation_size
from gridrl.scenarios.dataset import grid_fingerprint
from gridrl.scenarios.problem import ControlProblem
from gridrl.training.builders import NormalizedMLP, make_actor
from gridrl.training.checkpoint import (
    CheckpointMismatchError,
    check_layout,
)
from gridrl.training.policy_file import SHARED_DIR, read_policy_file, share_projection  # noqa: F401 (re-exported)
from gridrl.training.projection import ObservationProjection


class DeterministicPolicy(nn.Module):
    """The actor's deterministic action, tanh(loc): (B, observation_size) float32 -> (B, n_actions) in [-1, 1].

    The same numbers as the TorchRL ``ProbabilisticActor`` under ``ExplorationType.DETERMINISTIC``,
    without TensorDict plumbing (about 10x less overhead per call at batch 1).

    Attributes:
        n_actions: width of the action.
        obs_size: width of the observation it was built for (given, else the first ``nn.Linear``'s
            ``in_features``; None when neither tells).
        meta: the policy file's meta (grid, fingerprint, obs_size, n_actions, ...) when loaded with
            ``load_policy``, else empty; ``EnsembleDecider`` checks a fingerprint found here. Both survive
            ``quantize_policy`` (a deep copy).
    """

    def __init__(self, mlp: nn.Module, n_actions: int, obs_size: int | None = None, meta: dict | None = None):
        super().__init__()
        self.mlp = mlp
        self.n_actions = int(n_actions)
        if obs_size is None:
            first = next((m for m in mlp.modules() if isinstance(m, nn.Linear)), None)
            in_features = getattr(first, "in_features", 0)
            obs_size = int(in_features) if in_features else None
        self.obs_size = None if obs_size is None else int(obs_size)
        self.meta = dict(meta) if meta else {}

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.mlp(observation)[..., : self.n_actions])

    @property
    def projection(self) -> ObservationProjection | None:
        """The frozen observation projection in front of the MLP (large-grid presets), else None."""
        first = self.mlp[0] if isinstance(self.mlp, nn.Sequential) else None
        return first if isinstance(first, ObservationProjection) else None

    def act_on_features(self, features: torch.Tensor) -> torch.Tensor:
        """The action from already projected (B, n_components) features: ``forward`` without the projection."""
        return torch.tanh(self.mlp[1:](features)[..., : self.n_actions])


def _relu(x: np.ndarray) -> np.ndarray:
    return np.maximum(x, 0.0, out=x)


def _tanh(x: np.ndarray) -> np.ndarray:
    return np.tanh(x, out=x)


def _elu(alpha: float):
    return lambda x: np.where(x > 0.0, x, np.float32(alpha) * np.expm1(np.minimum(x, 0.0)))


#: elementwise activations a stacked ensemble applies, as numpy functions of float32 arrays (``builders.ACTIVATIONS``)
_ELEMENTWISE = {nn.ReLU: lambda m: _relu, nn.Tanh: lambda m: _tanh, nn.ELU: lambda m: _elu(m.alpha)}


def _mlp_layers(policy) -> tuple[NormalizedMLP, list[nn.Module]] | None:
    """The standardising MLP behind a policy's (optional) projection and its layers, or None where the
    policy is not a float ``DeterministicPolicy`` of linear layers and elementwise activations (a
    quantised copy, a foreign module)."""
    if not isinstance(policy, DeterministicPolicy):
        return None
    mlp = policy.mlp[1] if policy.projection is not None and len(policy.mlp) == 2 else policy.mlp
    if not isinstance(mlp, NormalizedMLP) or not isinstance(mlp.mlp, nn.Sequential):
        return None
    layers = list(mlp.mlp)
    if not all(type(m) is nn.Linear or type(m) in _ELEMENTWISE for m in layers):
        return None
    return mlp, layers


class StackedPolicies:
    """K policies of one architecture as one evaluation: (B, obs_size) -> (K, B, n_actions) float32 numpy, one
    batched matrix product per layer instead of K small ones, in numpy rather than torch: at batch 1 a forward
    pass is mostly per-operation overhead and reading the weights (five ieee118 agents, 608-256-256-54: torch's
    batched forward 0.30 ms, 0.58 after a power flow; this 0.12 / 0.32 ms). ``projection``: the observation
    projection the policies share (large-grid presets, ``DeterministicPolicy.projection``), applied once in front
    of them, in torch with its basis transposed (activsg2000's 9,634 x 512: 2.3 -> 0.9 ms). The last layer keeps
    only the action's rows (the actor's scale half is never used). The same numbers as each policy's own forward,
    up to float32 summation order. Build with ``StackedPolicies.of(policies, projection)``."""

    def __init__(
        self,
        normalizers: list[NormalizedMLP],
        layers: list[list[nn.Module]],
        n_actions: int,
        projection: ObservationProjection | None = None,
    ):
        self.n_actions = int(n_actions)
        numpy = lambda t: np.ascontiguousarray(t.detach().float().cpu().numpy())  # noqa: E731
        # torch's matrix-vector product reads the transposed basis faster than numpy's single-threaded one (0.9 ms
        # against 1.2), and numpy's threaded one (0.6 ms) leaves BLAS threads spinning on the cores the validation
        # power flows need next (4 ms slower)
        self.projection = None
        if projection is not None:
            # features of no principal direction (constant in the fitting data: case4661 2,023 of 19,058) left out
            basis = projection.basis.detach().float()
            used = basis.abs().amax(dim=1) > 0
            self.projection = (
                projection.obs_mean.detach().float()[used],
                projection.obs_std.detach().float()[used],
                basis[used].T.contiguous(),
                None if bool(used.all()) else used.nonzero().squeeze(1),
            )
        self.obs_mean = np.stack([numpy(m.obs_mean) for m in normalizers])[:, None]  # (K, 1, d)
        self.obs_std = np.stack([numpy(m.obs_std) for m in normalizers])[:, None]
        linear = [position for position, m in enumerate(layers[0]) if isinstance(m, nn.Linear)]
        self.weights, self.biases, self.activations = [], [], []
        for position in linear:
            rows = slice(None) if position != linear[-1] else slice(0, self.n_actions)
            self.weights.append(np.stack([numpy(ls[position].weight[rows].transpose(0, 1)) for ls in layers]))
            self.biases.append(np.stack([numpy(ls[position].bias[rows][None]) for ls in layers]))
            after = layers[0][position + 1] if position + 1 < len(layers[0]) else None
            self.activations.append(_ELEMENTWISE[type(after)](after) if type(after) in _ELEMENTWISE else None)

    @classmethod
    def of(cls, policies, projection: ObservationProjection | None = None) -> StackedPolicies | None:
        """The stack of ``policies`` (behind ``projection``, the one they share, if any), or None where they are
        not all float ``DeterministicPolicy`` MLPs with the same layer shapes, activations and action width
        (then each is evaluated on its own)."""
        parts = [_mlp_layers(p) for p in policies]
        if not policies or any(part is None for part in parts):
            return None
        signature = lambda layers: [  # noqa: E731
            (type(m), tuple(m.weight.shape) if isinstance(m, nn.Linear) else None, getattr(m, "alpha", None))
            for m in layers
        ]
        first = signature(parts[0][1])
        n_actions = {p.n_actions for p in policies}
        if len(n_actions) != 1 or any(signature(layers) != first for _, layers in parts):
            return None
        if not isinstance(parts[0][1][0], nn.Linear) or any(
            m.bias is None for _, ls in parts for m in ls if isinstance(m, nn.Linear)
        ):
            return None
        if any(type(a) is not nn.Linear and type(b) is not nn.Linear for a, b in zip(parts[0][1], parts[0][1][1:])):
            return None  # two activations in a row
        return cls([m for m, _ in parts], [layers for _, layers in parts], n_actions.pop(), projection)

    #: BLAS threads of the products (None: as numpy's BLAS is set). ``EnsembleDecider`` sets 1 where its validation
    #: runs on several threads: a threaded BLAS leaves its threads spinning on the cores those power flows need
    #: (activsg2000 agents without a projection, 9,634 inputs: the validation 4-8 ms slower); on one validation
    #: thread the BLAS threads help (ieee118: 0.1 ms)
    blas_threads: int | None = None
    #: threads of the shared projection's product for one observation, its output rows split between them
    #: (``EnsembleDecider(projection_threads=)``: the validation's threads, idle while the policies run)
    projection_threads: int = 1
    _pool: tuple[int, ThreadPoolExecutor] | None = None  # (its workers, the pool)

    def __call__(self, observation: np.ndarray | torch.Tensor) -> np.ndarray:
        """(K, B, n_actions) float32 actions in [-1, 1] of a (B, obs_size) observation."""
        if self.blas_threads is None:
            return self._forward(observation)
        with _blas_controller().limit(limits=self.blas_threads, user_api="blas"):
            return self._forward(observation)

    def _forward(self, observation: np.ndarray | torch.Tensor) -> np.ndarray:
        if self.projection is not None:
            mean, std, basis_t, used = self.projection
            x = torch.as_tensor(observation, dtype=torch.float32)
            z = ((x if used is None else x.index_select(1, used)) - mean) / std
            observation = self._project_one(basis_t, z[0])[None] if len(z) == 1 else z @ basis_t.T
        if isinstance(observation, torch.Tensor):
            observation = observation.detach().cpu().numpy()
        x = (np.asarray(observation, dtype=np.float32)[None] - self.obs_mean) / self.obs_std
        for w, b, act in zip(self.weights, self.biases, self.activations):
            x = np.matmul(x, w)
            x += b
            if act is not None:
                x = act(x)
        return np.tanh(x, out=x)

    def _project_one(self, basis_t: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """``basis_t @ z`` on ``projection_threads`` threads, each the product of a block of rows (torch leaves
        the interpreter lock while it multiplies): the same numbers as one product up to float32
        summation order."""
        n = min(int(self.projection_threads), basis_t.shape[0])
        if n <= 1:
            return torch.mv(basis_t, z)
        if self._pool is None or self._pool[0] != n - 1:
            self._pool = (n - 1, ThreadPoolExecutor(max_workers=n - 1, thread_name_prefix="gridrl-projection"))
        out = torch.empty(basis_t.shape[0], dtype=basis_t.dtype)
        bounds = np.linspace(0, basis_t.shape[0], n + 1).astype(int)
        blocks = list(zip(bounds[:-1], bounds[1:]))
        futures = [self._pool[1].submit(torch.mv, basis_t[a:b], z, out=out[a:b]) for a, b in blocks[1:]]
        torch.mv(basis_t[blocks[0][0] : blocks[0][1]], z, out=out[blocks[0][0] : blocks[0][1]])
        for future in futures:
            future.result()
        return out


@functools.cache
def _blas_controller() -> ThreadpoolController:
    return ThreadpoolController()  # inspects the loaded libraries once (milliseconds); a limit costs about 15 us


def deterministic_policy(actor, n_actions: int) -> DeterministicPolicy:
    """Wrap the MLP of a ``make_actor`` policy (``ProbabilisticActor`` -> ``TensorDictModule`` -> Sequential),
    with its observation projection in front when it has one."""
    layers = actor.module[0].module[:-1]  # without the NormalParamExtractor
    mlp = layers[0] if len(layers) == 1 else layers
    obs_size = layers[0].obs_mean.numel() if isinstance(layers[0], ObservationProjection) else None
    return DeterministicPolicy(mlp, n_actions, obs_size=obs_size).eval()


def is_safe_agent(meta: dict) -> bool:
    """Whether a policy file's agent (its ``meta``) learned under the safety constraint (SSAC, with or without a
    behaviour-cloning start): plain SAC's policies do not enter a validated ensemble."""
    return str(meta.get("algo", "")).split("_")[0] != "sac"


def policy_from_state(
    state: dict, path: Path, problem: ControlProblem | None = None, fingerprint: str | None = None
) -> tuple[DeterministicPolicy, dict]:
    """The deterministic policy in a ``read_policy_file`` content; see ``load_policy``. ``fingerprint``: the grid
    fingerprint it must carry (default: ``problem``'s grid's; another grid's for a changed grid of its layout)."""
    try:
        meta, algo = dict(state["meta"]), state["config"]["algo"]
        actor_state = state["actor"]
    except (KeyError, TypeError) as err:
        raise CheckpointMismatchError(f"{path}: not a gridrl policy file (missing {err})") from None
    if problem is not None:
        grid = problem.grid
        check_layout(
            path,
            meta,
            grid_fingerprint(problem) if fingerprint is None else fingerprint,
            observation_size(grid),
            grid.n_plant + len(grid.controllable_loads),
            target=f"grid {grid.name!r}",
        )
    actor = make_actor(
        int(meta["obs_size"]),
        int(meta["n_actions"]),
        list(algo["hidden"]),
        algo.get("activation", "relu"),
        projection=int(algo.get("observation_projection") or 0),
    )
    actor.load_state_dict(actor_state)
    meta["path"] = str(path)
    policy = deterministic_policy(actor, int(meta["n_actions"]))
    policy.obs_size, policy.meta = int(meta["obs_size"]), dict(meta)
    return policy, meta


def load_policy(path: str | Path, problem: ControlProblem | None = None) -> tuple[DeterministicPolicy, dict]:
    """Load ``policy.pt`` written by the training loop (a run folder or the file itself).

    With ``problem``, the checkpoint's grid fingerprint and observation layout must match it,
    else ``CheckpointMismatchError`` names both. Returns (policy, meta) where meta has at least
    grid, fingerprint, obs_size, n_actions, algo, seed.
    """
    path, state = read_policy_file(path)
    return policy_from_state(state, path, problem)


def quantize_policy(policy: DeterministicPolicy) -> nn.Module:
    """An int8 copy of ``policy`` (dynamic quantisation of every ``nn.Linear``, activations quantised per call).

    Batch-1 decisions on large grids are bound by reading the weights from memory; int8 weights
    read 4x less (measured: paper network on activsg2000, p99 6.1 -> 1.3 ms on one thread). Actions
    move by about 1e-3; ``EnsembleDecider`` validates whatever a policy proposes with an AC power
    flow, so a quantised agent cannot execute an unvalidated action.
    """
    import copy
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # torch.ao's eager quantisation is deprecated in favour of torchao
        return torch.ao.quantization.quantize_dynamic(copy.deepcopy(policy).eval(), {nn.Linear}, dtype=torch.qint8)


def half_weights(actor_state: dict) -> dict:
    """A copy of an actor's state dict with every weight matrix (2-d float tensor) in float16.

    Halves a policy file on large grids (activsg2000: the 9,634 x 512 observation projection); biases and the
    observation statistics stay float32. ``load_policy`` computes in float32 with the rounded weights."""
    return {
        k: v.to(torch.float16) if v.is_floating_point() and v.dim() == 2 else v.clone() for k, v in actor_state.items()
    }


def _onnx_half_initializers(path: Path) -> None:
    """Store the ONNX model's float32 weight matrices (2-d initializers) as float16, each followed by a
    Cast back to float32: the file halves and ONNX Runtime computes in float32 with the same rounded
    weights as a ``half_weights`` policy in PyTorch (whose biases and statistics stay float32 too)."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    model = onnx.load(str(path))
    graph, casts, kept = model.graph, [], []
    for init in graph.initializer:
        if init.data_type == TensorProto.FLOAT and len(init.dims) == 2:
            half = numpy_helper.from_array(numpy_helper.to_array(init).astype(np.float16), init.name + "_fp16")
            kept.append(half)
            casts.append(helper.make_node("Cast", [half.name], [init.name], to=TensorProto.FLOAT))
        else:
            kept.append(init)
    del graph.initializer[:]
    graph.initializer.extend(kept)
    nodes = casts + list(graph.node)
    del graph.node[:]
    graph.node.extend(nodes)
    onnx.checker.check_model(model)
    onnx.save(model, str(path))


def share_onnx_initializers(path: Path, min_elements: int = 1 << 20) -> None:
    """Move the ONNX model's initializers of at least ``min_elements`` (the observation projection) to
    content-addressed external files ``shared/<sha>.bin`` beside it, written once for every model that holds
    the same bytes; ONNX Runtime reads them from there (the model and its ``shared/`` folder travel together)."""
    import onnx
    from onnx import TensorProto, numpy_helper
    from onnx.external_data_helper import set_external_data

    model = onnx.load(str(path))
    for init in model.graph.initializer:
        if int(np.prod(init.dims)) < min_elements:
            continue
        values = numpy_helper.to_array(init)
        data = values.astype(values.dtype.newbyteorder("<")).tobytes()
        name = f"{SHARED_DIR}/{hashlib.sha256(data).hexdigest()[:16]}.bin"
        file = path.parent / name
        if not file.is_file():
            file.parent.mkdir(parents=True, exist_ok=True)
            tmp = file.with_name(file.name + ".tmp")
            tmp.write_bytes(data)
            tmp.replace(file)
        for field in ("float_data", "int32_data"):
            init.ClearField(field)
        init.raw_data = data
        set_external_data(init, location=name, offset=0, length=len(data))
        init.ClearField("raw_data")
        init.data_location = TensorProto.EXTERNAL
    onnx.save(model, str(path))
    onnx.checker.check_model(str(path))


def export_policy(
    policy: DeterministicPolicy, path: str | Path, obs_size: int, fmt: str = "export", half: bool = False
) -> Path:
    """Write ``policy`` for serving without gridrl: ``fmt="export"`` (``torch.export``, load with
    ``torch.export.load(path).module()``), ``"torchscript"`` (``torch.jit.load``) or ``"onnx"`` (input
    ``observation`` (batch, obs_size) float32, output ``action`` (batch, n_actions); for operators'
    C++ / .NET stacks through ONNX Runtime; needs the ``deploy`` extra). ``half`` (ONNX only): weights
    stored as float16, computed in float32 (for a policy whose weights are already float16-rounded, the
    same numbers). Atomic."""
    if half and fmt != "onnx":
        raise ValueError(f"half=True is for fmt='onnx' only, got fmt={fmt!r}")
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    example = torch.zeros(2, obs_size)
    batch = torch.export.Dim("batch", min=1, max=1 << 16)
    if fmt == "export":
        program = torch.export.export(policy, (example,), dynamic_shapes={"observation": {0: batch}})
        torch.export.save(program, tmp)
    elif fmt == "torchscript":
        torch.jit.trace(policy, example).save(str(tmp))
    elif fmt == "onnx":
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            program = torch.onnx.export(
                policy.eval(),
                (example,),
                input_names=["observation"],
                output_names=["action"],
                dynamic_shapes={"observation": {0: batch}},
                dynamo=True,
                verbose=False,
            )
        program.save(str(tmp))
        if half:
            _onnx_half_initializers(tmp)
    else:
        raise ValueError(f"export format must be 'export', 'torchscript' or 'onnx', got {fmt!r}")
    tmp.replace(path)
    return path
