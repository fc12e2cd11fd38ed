"""What makes a dataset: its config (``DatasetConfig``, checked on construction), the labels each
split gets, its chunks (``chunk_plan``), the grid fingerprint it is tied to, and the version of the
dataset format."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass

import numpy as np

from gridrl.errors import InputError
from gridrl.grid import ScenarioConfig
from gridrl.scenarios.problem import ControlProblem

# 2: setpoints clipped to unit limits, oracle labels honour them, angles referenced
# 3: oracle labels on the test split only (the train split on request), the optional AC-OPF optimum,
#    post and benchmark states warm-started (the same solutions to solver tolerance), meta["labels"]
# 4: the optimum's label holds the demand it sheds at each load (shed_mw)
DATASET_VERSION = 4
#: the labels that only some rows get (the benchmark's are in every row)
EXTRA_LABELS = ("oracle", "optimum")
#: ``RedispatchOracle`` presets a dataset may label with (its class methods of those names)
ORACLE_PRESETS = ("fast", "near_optimal")
#: config keys that do not change a dataset (so a run may resume another's chunks with other values)
RUN_ONLY_KEYS = ("n_workers", "n_threads")
#: where the chunks are solved (``make_dataset(executor=)``): processes on this machine, or Ray actors
#: (``gridrl.scenarios.executors``); neither changes the dataset
EXECUTORS = ("local", "ray")


class DatasetConfigError(InputError):
    """A dataset config value out of range; the message names the key."""


class DatasetResumeError(InputError):
    """An unfinished work folder was made by another grid, config or dataset version."""


@dataclass
class DatasetConfig:
    """What to generate.

    ``oracle``: label the test split with the re-dispatch oracle (``oracle_preset``: "fast", the
    oracle's default, or "near_optimal", closer to the AC optimum for about 3x the time). ``optimum``:
    label it with the AC-OPF optimum. ``oracle_test_size`` / ``optimum_test_size``: label only the test
    split's first rows so (None: every row; the others hold the label's ``labelled`` flag False, for
    grids where a label is too slow for every test row). ``oracle_train``: give the train split those
    labels too (all of its rows).
    ``n_workers`` processes, each solving its power flows on ``n_threads`` threads (neither changes
    the dataset). ``store_states`` None: store post-disturbance states for grids <= 500 buses.
    """

    n_snapshots: int = 1200
    test_size: int = 200
    seed: int = 0
    chunk_size: int = 256
    n_workers: int = 1
    oracle: bool = True
    store_states: bool | None = None
    freq_tolerance_hz: float = 0.02
    optimum: bool = False
    oracle_train: bool = False
    n_threads: int = 1
    oracle_preset: str = "fast"
    oracle_test_size: int | None = None
    optimum_test_size: int | None = None

    def __post_init__(self):
        def integer(key: str, low: int) -> None:
            value = getattr(self, key)
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < low:
                raise DatasetConfigError(f"dataset config {key}={value!r}: must be an integer >= {low}")

        for key, low in (
            ("n_snapshots", 1),
            ("test_size", 0),
            ("seed", 0),
            ("chunk_size", 1),
            ("n_workers", 1),
            ("n_threads", 1),
        ):
            integer(key, low)
        if self.test_size >= self.n_snapshots:
            raise DatasetConfigError(
                f"dataset config test_size={self.test_size}: must be below n_snapshots="
                f"{self.n_snapshots} (the rest is the train split)"
            )
        tol = self.freq_tolerance_hz
        if not isinstance(tol, (int, float)) or isinstance(tol, bool) or not np.isfinite(tol) or tol <= 0:
            raise DatasetConfigError(f"dataset config freq_tolerance_hz={tol!r}: must be a positive number of Hz")
        for key, allowed in (
            ("oracle", (True, False)),
            ("store_states", (None, True, False)),
            ("optimum", (True, False)),
            ("oracle_train", (True, False)),
        ):
            if getattr(self, key) not in allowed or not isinstance(getattr(self, key), (bool, type(None))):
                raise DatasetConfigError(f"dataset config {key}={getattr(self, key)!r}: must be one of {list(allowed)}")
        if self.oracle_preset not in ORACLE_PRESETS:
            raise DatasetConfigError(
                f"dataset config oracle_preset={self.oracle_preset!r}: must be one of {list(ORACLE_PRESETS)}"
            )
        for name in EXTRA_LABELS:
            key, size = f"{name}_test_size", getattr(self, f"{name}_test_size")
            if size is None:
                continue
            if not getattr(self, name):
                raise DatasetConfigError(f"dataset config {key}={size!r}: {name} is false, so no row gets that label")
            if not isinstance(size, (int, np.integer)) or isinstance(size, bool) or not 1 <= size <= self.test_size:
                raise DatasetConfigError(
                    f"dataset config {key}={size!r}: must be an integer in [1, test_size={self.test_size}] or null"
                )
        if self.oracle_train and not (self.oracle or self.optimum):
            raise DatasetConfigError(
                "dataset config oracle_train=True: gives the train split the test split's oracle / optimum "
                "labels, but oracle and optimum are both false"
            )

    def identity(self) -> dict:
        """The keys that make a dataset (all but ``RUN_ONLY_KEYS``), as stored in a work folder."""
        out = dataclasses.asdict(self)
        for key in RUN_ONLY_KEYS:
            out.pop(key)
        return out

    def labels(self, split: str) -> list[str]:
        """The labels the ``split`` ("train" or "test") rows get (an empty test split: none but the benchmark's)."""
        labelled = (split == "test" and self.test_size > 0) or (split == "train" and self.oracle_train)
        return ["benchmark"] + ([k for k in EXTRA_LABELS if getattr(self, k)] if labelled else [])

    def labelled_rows(self, name: str, chunk: Chunk) -> np.ndarray:
        """(chunk.size - chunk.label_from,) bool: which of ``chunk``'s rows from ``label_from`` on get label
        ``name`` (all of them, but for the test rows past ``<name>_test_size``)."""
        size = getattr(self, f"{name}_test_size")
        stop = self.n_snapshots if size is None else self.n_snapshots - self.test_size + size
        return np.arange(chunk.start + chunk.label_from, chunk.stop) < stop


@dataclass(frozen=True)
class Chunk:
    """Rows ``[start, start + size)`` of a dataset; rows ``>= start + label_from`` get the extra labels."""

    index: int
    start: int
    size: int
    label_from: int

    @property
    def stop(self) -> int:
        return self.start + self.size


def chunk_plan(config: DatasetConfig) -> list[Chunk]:
    """The chunks of a dataset, in row order."""
    n_train = config.n_snapshots - config.test_size
    extra = config.oracle or config.optimum
    plan = []
    for index, start in enumerate(range(0, config.n_snapshots, config.chunk_size)):
        size = min(config.chunk_size, config.n_snapshots - start)
        if not extra:
            label_from = size
        elif config.oracle_train:
            label_from = 0
        else:
            label_from = int(np.clip(n_train - start, 0, size))
        plan.append(Chunk(index, start, size, label_from))
    return plan


def scenario_identity(sc: ScenarioConfig) -> dict:
    """The sampling settings a dataset's snapshots come from (a grid's ``scenario``): recorded in its meta and
    work folder, so that a split made for another load range, outage rate or HVDC level says so and is never
    resumed under other settings. ``outage_candidates``: branch rows (empty: the default rule,
    ``Grid.outage_candidate_rows``)."""
    return {
        "load_scale": [sc.load_scale_low, sc.load_scale_high],
        "monopole_probability": sc.monopole_probability,
        "line_outage_probability": sc.line_outage_probability,
        "outage_candidates": list(sc.outage_candidates),
        "hvdc_scale": sc.hvdc_scale,
    }


def grid_fingerprint(problem: ControlProblem) -> str:
    """Hash of the case data, monitored set and limits: a dataset or checkpoint is tied to it."""
    g = problem.grid
    h = hashlib.sha256()
    for arr in (g.case.bus, g.case.gen, g.case.branch, problem.limit_mw):
        h.update(np.ascontiguousarray(arr, dtype=np.float64).tobytes())
    h.update(json.dumps([(m.name, m.branches.tolist(), m.signs.tolist()) for m in g.monitored]).encode())
    h.update(json.dumps([(x.name, x.bus, x.p_mw, x.poles) for x in g.hvdc]).encode())
    return h.hexdigest()[:16]
