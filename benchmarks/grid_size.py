"""How each stage costs against grid size: one row per grid, every stage measured in the same run.

Run: ``python benchmarks/grid_size.py [--grids ieee39,ieee118,activsg2000,case4661] [--seconds 3] [--snapshots 8]
[--out docs/scaling/grid_size.md]``

Per grid, on one core (the BLAS/OpenMP thread counts are set to 1 before numpy is imported, torch runs on one
thread, every power flow on one thread), on ``--snapshots`` snapshots of ``SnapshotSampler(problem).sample(n,
default_rng(0))`` where a stage needs them:

1. ``power flow``: ms per ``ControlProblem.solve`` of one row, a sampled snapshot's post-disturbance state
   (``powerflow.measure``: median, interleaved with lightsim2grid's raw ``ac_pf`` on the engine's model,
   ``env_throughput.raw_rate``'s call);
2. ``env``: steps/s of ``make_env(FrequencyControlEnv(...))`` at batch 64 on sampled snapshots (a step and the
   reset after it: 3 power flows per env), random actions (``env_throughput.env_rate``);
3. ``dataset``: snapshots/s of ``make_dataset`` with the benchmark's labels only (``DatasetConfig(oracle=False)``,
   256 snapshots in chunks of 128, one worker; runs repeated for ``--seconds``, medians), its one-off cost (a
   one-snapshot run, in turn with them) taken out, as ``dataset_throughput.py`` does (``run_dataset``);
4. ``oracle``: ms per snapshot (median) of ``RedispatchOracle.fast`` and ``.near_optimal`` (``oracle._run``:
   interleaved, after an untimed warm-up solve each), and of the AC-OPF optimum (``ACOptimum.solve`` warm-started
   from the post-disturbance state, as ``optimum.py``; its one-off NLP build in seconds beside it);
5. ``SAC update``: ms (median) of one ``Learner.update`` (``make_learner``, which builds the train recipe's loss
   with ``make_loss``: Hydra compose of ``conf/train.yaml`` with ``grid=<name>``, the grid's preset networks and
   critic features) on a random batch of the replay buffer's shape (``optim.batch_size`` rows; where the preset
   sets ``algo.observation_projection`` the networks see the projected observation, as the buffer holds it);
6. ``decision``: p99 ms of ``EnsembleDecider.decide`` with five policies of the preset's actor (random weights,
   the preset's projection in front where it has one), the post-disturbance state passed in: observation, the
   five policies and the AC validation of their proposals, on one validation thread (``decision_latency.py``'s
   sum of ``timings_ms``; a fallback's time left out).

Throughputs run for ``--seconds`` each. The table (markdown) is printed and written to ``--out``, a log-log figure
of every stage's ms (throughputs as ms per step / snapshot) against the number of buses beside it
(``grid_size.png``). The 1-minute load average is printed with every grid: timings taken beside other work are
not the machine's.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import importlib.util  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402
from hydra import compose, initialize_config_dir  # noqa: E402
from tensordict import TensorDict  # noqa: E402

from gridrl.deploy import EnsembleDecider, Snapshot, deterministic_policy  # noqa: E402
from gridrl.envs import FrequencyControlEnv, make_env, observation_size  # noqa: E402
from gridrl.grid import load_grid  # noqa: E402
from gridrl.powerflow import auto_algorithm  # noqa: E402
from gridrl.scenarios.optimum import ACOptimum  # noqa: E402
from gridrl.scenarios.oracle import RedispatchOracle  # noqa: E402
from gridrl.scenarios.problem import ControlProblem  # noqa: E402
from gridrl.scenarios.sampler import SnapshotSampler  # noqa: E402
from gridrl.training.builders import DC_STATE_KEYS, make_actor  # noqa: E402
from gridrl.training.learner import make_learner  # noqa: E402
from gridrl.training.projection import ObservationProjection  # noqa: E402


def _sibling(name: str):
    """A benchmark script of this folder as a module (the folder is no package)."""
    spec = importlib.util.spec_from_file_location(f"benchmarks_{name}", Path(__file__).with_name(f"{name}.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    powerflow_bench = _sibling("powerflow")
env_bench = _sibling("env_throughput")
dataset_bench = _sibling("dataset_throughput")
oracle_bench = _sibling("oracle")
latency_bench = _sibling("decision_latency")

CONF = str(ROOT / "conf")
ENV_BATCH = 64
DATASET_SNAPSHOTS, DATASET_CHUNK = 256, 128
ENSEMBLE = 5
MIN_DECISIONS, WARMUP_DECISIONS = 50, 5
#: the figure's curves: (label, GridRow attribute, how a value becomes ms)
CURVES = (
    ("power flow (adapter)", "pf_ms", float),
    ("raw ac_pf", "raw_pf_ms", float),
    ("env ms / step (batch 64)", "env_steps_per_s", lambda rate: 1e3 / rate),
    ("dataset ms / snapshot", "dataset_per_s", lambda rate: 1e3 / rate),
    ("oracle fast", "oracle_fast_ms", float),
    ("oracle near_optimal", "oracle_near_ms", float),
    ("AC optimum", "optimum_ms", float),
    ("SAC update", "update_ms", float),
    ("decision p99", "decision_p99_ms", float),
)


@dataclass
class GridRow:
    """One grid's figures (ms unless named a rate)."""

    grid: str
    buses: int
    plants: int
    obs_size: int
    network: str = ""
    load: str = ""
    pf_ms: float = float("nan")
    raw_pf_ms: float = float("nan")
    env_steps_per_s: float = float("nan")
    dataset_per_s: float = float("nan")
    oracle_fast_ms: float = float("nan")
    oracle_near_ms: float = float("nan")
    optimum_ms: float = float("nan")
    optimum_build_s: float = float("nan")
    update_ms: float = float("nan")
    decision_p99_ms: float = float("nan")

    def cells(self) -> list[str]:
        f = lambda v, fmt: "-" if not np.isfinite(v) else format(v, fmt)  # noqa: E731
        return [
            self.grid,
            str(self.buses),
            str(self.plants),
            str(self.obs_size),
            f"{f(self.pf_ms, '.2f')} ({f(self.raw_pf_ms, '.2f')})",
            f(self.env_steps_per_s, ",.0f"),
            f(self.dataset_per_s, ",.0f"),
            f"{f(self.oracle_fast_ms, '.1f')} / {f(self.oracle_near_ms, '.1f')}",
            f"{f(self.optimum_ms, ',.0f')} ({f(self.optimum_build_s, '.1f')} s)",
            f"{f(self.update_ms, '.1f')} ({self.network})",
            f(self.decision_p99_ms, ".2f"),
            self.load,
        ]


HEADER = (
    "grid",
    "buses",
    "plants",
    "obs size",
    "power flow ms (raw ac_pf)",
    f"env steps/s (batch {ENV_BATCH})",
    "dataset snapshots/s",
    "oracle ms fast / near_optimal",
    "AC optimum ms (build)",
    "SAC update ms (networks)",
    f"decision p99 ms (ensemble of {ENSEMBLE})",
    "load (1 min) before -> after",
)


def load_average() -> float:
    return os.getloadavg()[0]


# ---------------------------------------------------------------------------------------------- stages
def power_flow_ms(problem: ControlProblem, batch, seconds: float) -> tuple[float, float]:
    """Median ms of ``problem.solve`` on one post-disturbance row and of lightsim2grid's raw ``ac_pf``."""
    row = batch.post_inputs().rows(slice(0, 1))
    model, v0 = problem.engine.model, problem.engine.v_init
    m = powerflow_bench.measure(
        {"adapter": lambda: problem.solve(row), "raw": lambda: model.ac_pf(v0.copy(), 20, 1e-8)},
        repeats=100_000,
        budget_s=seconds,
    )
    return 1e3 * m["adapter"][0], 1e3 * m["raw"][0]


def env_steps_per_s(grid, problem: ControlProblem, seconds: float) -> float:
    """Steps/s of the TorchRL env at batch ``ENV_BATCH`` on sampled snapshots."""
    base = FrequencyControlEnv(grid, batch_size=(ENV_BATCH,), problem=problem, seed=0)
    return env_bench.env_rate(make_env(base), ENV_BATCH, seconds)


def dataset_per_s(grid, seconds: float) -> float:
    """Snapshots/s of ``make_dataset`` with benchmark labels, one worker, its one-off cost (a one-snapshot run)
    taken out: runs of ``DATASET_SNAPSHOTS`` and one-snapshot runs in turn for ``seconds`` (at least one of each),
    medians of both."""
    runs: dict[str, list[float]] = {"setup": [], "run": []}
    base = dict(seed=0, n_workers=1, test_size=0, oracle=False)
    start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="grid_size_") as scratch_dir:
        scratch = Path(scratch_dir)
        while not runs["run"] or time.perf_counter() - start < seconds:
            runs["setup"].append(dataset_bench.run_dataset(grid, scratch, n_snapshots=1, chunk_size=1, **base)[0])
            runs["run"].append(
                dataset_bench.run_dataset(
                    grid, scratch, n_snapshots=DATASET_SNAPSHOTS, chunk_size=DATASET_CHUNK, **base
                )[0]
            )
    return DATASET_SNAPSHOTS / max(float(np.median(runs["run"]) - np.median(runs["setup"])), 1e-9)


def oracle_ms(problem: ControlProblem, batch, n: int) -> tuple[float, float]:
    """Median ms per snapshot of the ``fast`` and ``near_optimal`` oracle presets."""
    runs = oracle_bench._run(
        {"fast": RedispatchOracle.fast(problem), "near_optimal": RedispatchOracle.near_optimal(problem)}, batch, n
    )
    return float(np.median(runs["fast"]["wall_ms"])), float(np.median(runs["near_optimal"]["wall_ms"]))


def optimum_ms(problem: ControlProblem, batch, n: int) -> tuple[float, float]:
    """Median ms per snapshot of ``ACOptimum.solve`` (warm start: the post-disturbance state) and its build s."""
    start = time.perf_counter()
    optimum = ACOptimum(problem)
    build_s = time.perf_counter() - start
    inputs = batch.post_inputs()
    ms = [optimum.solve(inputs.rows(slice(i, i + 1)), batch.post.rows(slice(i, i + 1))).solve_ms for i in range(n)]
    return float(np.median(ms)), build_s


def train_config(name: str):
    """``conf/train.yaml`` composed with ``grid=<name>`` (the grid's preset)."""
    with initialize_config_dir(config_dir=CONF, version_base=None):
        return compose("train", overrides=[f"grid={name}"])


def projection_of(cfg, obs_size: int) -> ObservationProjection | None:
    n_components = int(cfg.algo.get("observation_projection") or 0)
    return ObservationProjection(obs_size, n_components) if n_components else None


def random_replay_batch(learner, obs_width: int, n_actions: int, rows: int) -> TensorDict:
    """``rows`` random transitions of the replay buffer's shape: the (projected) observations, and the DC states
    beside them where the learner keeps them (``learner.consequences``)."""
    data = {
        "observation": torch.randn(rows, obs_width),
        "action": torch.rand(rows, n_actions) * 2 - 1,
        ("next", "observation"): torch.randn(rows, obs_width),
        ("next", "reward"): torch.randn(rows, 1),
        ("next", "cost"): (torch.rand(rows, 1) < 0.1).float(),
        ("next", "done"): torch.ones(rows, 1, dtype=torch.bool),
        ("next", "terminated"): torch.ones(rows, 1, dtype=torch.bool),
    }
    if learner.consequences is not None:
        width = learner.consequences.state_size
        for key in DC_STATE_KEYS:
            data[key] = torch.randn(rows, width)
    return TensorDict(data, [rows])


def sac_update_ms(cfg, problem: ControlProblem, obs_size: int, n_actions: int, seconds: float) -> float:
    """Median ms of one ``Learner.update`` of the grid's training preset on a random replay batch."""
    projection = projection_of(cfg, obs_size)
    learner = make_learner(cfg, obs_size, n_actions, None, projection, problem)
    width = projection.n_components if projection is not None else obs_size
    sample = random_replay_batch(learner, width, n_actions, int(cfg.optim.batch_size))
    learner.update(sample)  # warm-up outside measure's own
    m = powerflow_bench.measure({"update": lambda: learner.update(sample)}, repeats=100_000, budget_s=seconds)
    return 1e3 * m["update"][0]


def ensemble_policies(cfg, grid, obs_size: int) -> list:
    """Five deterministic policies of the preset's actor, random weights; the preset's projection (one random
    basis, the same for all five, as the seeds of a preset share theirs) in front where it has one."""
    n_components = int(cfg.algo.get("observation_projection") or 0)
    basis = None
    if n_components:
        basis = torch.randn(obs_size, n_components, generator=torch.Generator().manual_seed(0)) / obs_size**0.5
    policies = []
    for seed in range(ENSEMBLE):
        torch.manual_seed(seed)
        actor = make_actor(obs_size, grid.n_plant, list(cfg.network_hidden), cfg.algo.activation, n_components)
        policy = deterministic_policy(actor, grid.n_plant)
        if basis is not None:
            policy.projection.basis.copy_(basis)
        policies.append(policy)
    return policies


def decision_p99_ms(cfg, problem: ControlProblem, batch, n: int, seconds: float) -> float:
    """p99 ms of a validated decision (observation + policies + AC validation), the post state passed in."""
    policies = ensemble_policies(cfg, problem.grid, observation_size(problem.grid))
    decider = EnsembleDecider(problem, policies, fallback="benchmark", validation_threads=1)
    snaps = [Snapshot.from_batch(batch, i) for i in range(n)]
    posts = [batch.post.rows(slice(i, i + 1)) for i in range(n)]
    times, start, r = [], time.perf_counter(), 0
    with torch.no_grad():
        while r < WARMUP_DECISIONS + MIN_DECISIONS or time.perf_counter() - start < seconds:
            i = r % n
            t = decider.decide(snaps[i], post=posts[i]).timings_ms
            times.append(t["observation"] + t["policies"] + t["validation"])
            r += 1
    return latency_bench.percentiles(times[WARMUP_DECISIONS:])[1]


def bench_grid(name: str, seconds: float, n: int) -> GridRow:
    grid = load_grid(name)
    problem = ControlProblem(grid)
    batch = SnapshotSampler(problem).sample(n, np.random.default_rng(0))
    cfg = train_config(name)
    obs_size = observation_size(grid)
    n_actions = grid.n_plant + len(grid.controllable_loads)
    hidden = "x".join(str(h) for h in cfg.network_hidden)
    n_components = int(cfg.algo.get("observation_projection") or 0)
    network = hidden + (f", PCA {n_components}" if n_components else "")
    row = GridRow(name, grid.n_bus, grid.n_plant, obs_size, network=network)
    before = load_average()
    print(f"{name}: {grid.n_bus} buses, {grid.n_plant} plants, observation {obs_size}; load {before:.2f}", flush=True)

    def stage(label: str, fn):
        t = time.perf_counter()
        out = fn()
        print(f"  {label}: {time.perf_counter() - t:.1f} s, load {load_average():.2f}", flush=True)
        return out

    row.pf_ms, row.raw_pf_ms = stage("power flow", lambda: power_flow_ms(problem, batch, seconds))
    row.env_steps_per_s = stage("env", lambda: env_steps_per_s(grid, problem, seconds))
    row.dataset_per_s = stage("dataset", lambda: dataset_per_s(grid, seconds))
    row.oracle_fast_ms, row.oracle_near_ms = stage("oracle", lambda: oracle_ms(problem, batch, n))
    row.optimum_ms, row.optimum_build_s = stage("AC optimum", lambda: optimum_ms(problem, batch, n))
    row.update_ms = stage("SAC update", lambda: sac_update_ms(cfg, problem, obs_size, n_actions, seconds))
    row.decision_p99_ms = stage("decision", lambda: decision_p99_ms(cfg, problem, batch, n, seconds))
    after = load_average()
    row.load = f"{before:.2f} -> {after:.2f}"
    print(f"{name}: load average (1 min) {before:.2f} before, {after:.2f} after", flush=True)
    return row


# ---------------------------------------------------------------------------------------------- output
def markdown(rows: list[GridRow], preamble: str) -> str:
    lines = [preamble, "", "| " + " | ".join(HEADER) + " |", "|" + "---|" * len(HEADER)]
    lines += ["| " + " | ".join(r.cells()) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def figure(rows: list[GridRow], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = sorted(rows, key=lambda r: r.buses)
    buses = [r.buses for r in rows]
    fig, ax = plt.subplots(figsize=(9.0, 5.0))
    for label, attr, to_ms in CURVES:
        values = [to_ms(getattr(r, attr)) for r in rows]
        ax.plot(buses, values, marker="o", label=label)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xticks(buses, [f"{r.grid}\n{r.buses}" for r in rows])
    ax.minorticks_off()
    ax.set_xlabel("buses")
    ax.set_ylabel("ms (per call, env step or snapshot)")
    ax.set_title("Cost of each stage against grid size (one core)")
    ax.grid(True, which="major", alpha=0.3)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grids", default="ieee39,ieee118,activsg2000,case4661", help="comma-separated grid names")
    ap.add_argument("--seconds", type=float, default=3.0, help="seconds per throughput measurement")
    ap.add_argument("--snapshots", type=int, default=8, help="sampled snapshots for oracle, optimum and decisions")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "scaling" / "grid_size.md", help="markdown table")
    args = ap.parse_args(argv)
    if args.snapshots <= 0 or args.seconds <= 0:
        ap.error("--snapshots and --seconds must be positive")
    warnings.simplefilter("ignore")
    torch.set_num_threads(1)
    names = [g.strip() for g in args.grids.split(",") if g.strip()]
    start_load = load_average()
    print(f"{os.cpu_count()} CPUs; power-flow solver {auto_algorithm()}; load average (1 min) {start_load:.2f}")
    rows = [bench_grid(name, args.seconds, args.snapshots) for name in names]
    preamble = (
        f"# Cost of each stage against grid size\n\n"
        f"`python benchmarks/grid_size.py --grids {','.join(names)} --seconds {args.seconds:g} "
        f"--snapshots {args.snapshots}`; {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
        f"one core (torch 1 thread, power flows 1 thread, BLAS 1 thread), Python {platform.python_version()}, "
        f"torch {torch.__version__}; load average (1 min) {start_load:.2f} at the start, {load_average():.2f} "
        "at the end.\n\n"
        "power flow: median ms of `ControlProblem.solve` on one post-disturbance row (raw lightsim2grid `ac_pf` "
        f"on the engine's model); env: TorchRL env at batch {ENV_BATCH} on sampled snapshots, step + reset; "
        f"dataset: `make_dataset` with benchmark labels, {DATASET_SNAPSHOTS} snapshots, one worker, one-off cost "
        f"out; oracle / AC optimum: median ms per snapshot over {args.snapshots} sampled snapshots (the optimum's "
        "one-off NLP build in seconds); SAC update: median ms of one `Learner.update` of the grid's training "
        "preset at `optim.batch_size` (hidden layers, PCA width where the preset projects the observation); "
        f"decision: p99 ms of the validated ensemble of {ENSEMBLE} preset actors with random weights (observation, "
        "policies, AC validation on one thread; post-disturbance state passed in)."
    )
    text = markdown(rows, preamble)
    print()
    print(text)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    png = args.out.with_name("grid_size.png")
    figure(rows, png)
    print(f"wrote {args.out} and {png}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
