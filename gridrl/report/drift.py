"""The drift study: a report's agents, unchanged, on test splits sampled away from their training distribution
(loads below and above the trained 90-110 %, branch outages they never saw, HVDC infeeds scheduled below or above
their rating), each split evaluated like the report's own (``make_report``), then summarised in one table and one
figure against load level.

A split is the grid with its ``scenario`` changed (``DriftSplit.changes``: ``load_scale``,
``line_outage_probability``, ``hvdc_scale``), or the grid itself changed (``gens_out``: generator rows out of service
in every snapshot, their plants kept in the agents' layout with no reserve: the overlay's ``out_of_service`` with
``keep_plants``); its snapshots, oracle and optimum labels come from ``make_dataset`` with the same settings, which
is what ``DriftSplit.make_dataset_command`` prints.
"""

from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gridrl.errors import InputError
from gridrl.grid import Grid, build_grid
from gridrl.report.evaluation import FALLBACK_LABELS
from gridrl.report.paper import make_report
from gridrl.report.tables import scenario_sentence
from gridrl.scenarios.dataset import DatasetConfig, grid_fingerprint
from gridrl.scenarios.problem import ControlProblem, InfeasibleDispatchError
from gridrl.training.splits import cached_split

#: the scenario keys a split may change, and how each is written in a make_dataset override
SCENARIO_KEYS = ("load_scale", "line_outage_probability", "hvdc_scale")
#: the grid change a split may make: generator rows (1-based) out of service, or this rule choosing one
GRID_KEYS = ("gens_out",)
#: ``gens_out``'s rule: the largest in-service unit (by Pmax) of the first HVDC infeed's receiving area whose
#: outage leaves a feasible nominal dispatch
LARGEST_RECEIVING = "largest_in_receiving_area"
DRIFT_FIGURE = "drift_load_level.png"


@dataclass(frozen=True)
class DriftSplit:
    """One test split away from the training distribution: its name and the scenario settings it changes."""

    name: str
    changes: dict

    @property
    def gens_out(self) -> list[int]:
        """The generator rows (1-based) this split takes out of service (none for a scenario change)."""
        return [int(x) for x in self.changes.get("gens_out", [])]

    def grid(self, grid: Grid, overlay: dict | None = None) -> Grid:
        """``grid`` with this split's scenario, or rebuilt from its ``overlay`` mapping with the split's units out
        of service (their plants kept)."""
        unknown = sorted(set(self.changes) - set(SCENARIO_KEYS) - set(GRID_KEYS))
        if unknown:
            raise InputError(
                f"drift split {self.name!r}: unknown scenario keys {unknown}; expected {SCENARIO_KEYS} or {GRID_KEYS}"
            )
        values = {k: v for k, v in self.changes.items() if k in SCENARIO_KEYS}
        if "load_scale" in values:
            low, high = (float(x) for x in values.pop("load_scale"))
            if not 0 < low <= high:
                raise InputError(f"drift split {self.name!r}: load_scale {[low, high]}: expected 0 < low <= high")
            values.update(load_scale_low=low, load_scale_high=high)
        if not 0 <= float(values.get("line_outage_probability", 0.0)) <= 1:
            raise InputError(f"drift split {self.name!r}: line_outage_probability must lie in [0, 1]")
        if float(values.get("hvdc_scale", 1.0)) <= 0:
            raise InputError(f"drift split {self.name!r}: hvdc_scale must be positive")
        if "gens_out" in self.changes:
            gens = self.changes["gens_out"]
            if overlay is None:
                raise InputError(f"drift split {self.name!r}: gens_out needs the grid's overlay (grid_config=)")
            if gens == LARGEST_RECEIVING:
                raise InputError(f"drift split {self.name!r}: gens_out {gens!r} is a rule: resolve() the split first")
            if not (isinstance(gens, list) and gens and all(isinstance(x, int) and x >= 1 for x in gens)):
                raise InputError(
                    f"drift split {self.name!r}: gens_out must be {LARGEST_RECEIVING!r} or a list of generator "
                    f"rows (1-based), got {gens!r}"
                )
            grid = build_grid(units_out(overlay, self.gens_out), overlay_path=grid.overlay_path)
        return dataclasses.replace(grid, scenario=dataclasses.replace(grid.scenario, **values))

    def resolve(self, grid: Grid, overlay: dict | None) -> DriftSplit:
        """This split with ``gens_out``'s rule replaced by the generator row it picks (``LARGEST_RECEIVING``)."""
        if self.changes.get("gens_out") != LARGEST_RECEIVING:
            return self
        if overlay is None:
            raise InputError(f"drift split {self.name!r}: gens_out needs the grid's overlay (grid_config=)")
        area = grid.bus_area[grid.hvdc[0].bus]
        units = np.flatnonzero(grid.gen_in_service & (grid.bus_area[grid.gen_bus] == area))
        for row in units[np.argsort(-grid.gen_p_max_mw[units], kind="stable")]:
            try:
                ControlProblem(build_grid(units_out(overlay, [int(row) + 1]), overlay_path=grid.overlay_path))
            except InfeasibleDispatchError:
                continue
            return DriftSplit(self.name, {**self.changes, "gens_out": [int(row) + 1]})
        raise InputError(f"drift split {self.name!r}: no unit of area {area} can go out with a feasible dispatch")

    def overrides(self, overlay: dict | None = None) -> str:
        """The split's settings as Hydra overrides of a ``grid`` config (``overlay``: the grid's, whose own units
        out the split's add to)."""
        parts = []
        for k, v in self.changes.items():
            if k == "load_scale":
                parts.append(f"grid.scenario.{k}=[{','.join(f'{x:g}' for x in v)}]")
            elif k == "gens_out":
                gens = units_out(overlay or {}, self.gens_out)["out_of_service"]["gens"]
                rows = ",".join(str(x) for x in gens)
                parts.append(f"'++grid.out_of_service.gens=[{rows}]' ++grid.out_of_service.keep_plants=true")
            else:
                parts.append(f"grid.scenario.{k}={v:g}")
        return " ".join(parts)

    def make_dataset_command(
        self, grid_name: str, config: DatasetConfig, out_dir: str, overlay: dict | None = None
    ) -> str:
        return (
            f"python recipes/make_dataset.py grid={grid_name} n_snapshots={config.n_snapshots} "
            f"test_size={config.test_size} seed={config.seed} chunk_size={config.chunk_size} "
            f"oracle_preset={config.oracle_preset} optimum={str(config.optimum).lower()} {self.overrides(overlay)} "
            f"out_dir={out_dir}"
        )


def units_out(overlay: dict, rows: list[int]) -> dict:
    """An overlay mapping with generator ``rows`` (1-based) out of service besides its own, plants kept."""
    data = dict(overlay)
    out = dict(data.get("out_of_service") or {})
    out["gens"] = sorted({*[int(x) for x in out.get("gens") or []], *rows})
    out["keep_plants"] = True
    data["out_of_service"] = out
    return data


def split_dataset(drifted: Grid, config: DatasetConfig, out_dir: Path) -> dict:
    """The dataset of a split's grid (``DriftSplit.grid``) in ``out_dir`` (made where missing or made by other
    settings); its meta."""
    _, _, meta = cached_split(drifted, out_dir, config, grid_fingerprint(ControlProblem(drifted)))
    return meta


def _shown(path: Path) -> str:
    """``path`` relative to the working folder when it lies under it (the commands a user retypes)."""
    return os.path.relpath(path) if Path(os.path.abspath(path)).is_relative_to(Path.cwd()) else str(path)


def _range(values: list[float], fmt: str) -> str:
    values = [v for v in values if np.isfinite(v)]  # an agent that solves nothing has no share
    if not values:
        return "-"
    lo, hi = min(values), max(values)
    return format(lo, fmt) if np.isclose(lo, hi) else f"{format(lo, fmt)}-{format(hi, fmt)}"


def _percent_range(values: list[float]) -> str:
    return _range([100 * v for v in values], ".2f") + " %" if values else "-"


def summary_row(name: str, report: dict) -> dict:
    """The drift table's figures of one split's report: per algorithm the agents' success and optimum share
    (ranges over seeds), the validated ensemble's, its fallback share and executed unsafe decisions."""
    row = {"split": name, "sampled": scenario_sentence(report.get("scenario")), "snapshots": report["test_snapshots"]}
    for algo in ("ssac", "sac"):
        agents = [a for a in report["agents"] if a["algo"] == algo]
        row[f"{algo}_success"] = [a["success_rate"] for a in agents]
        row[f"{algo}_share"] = [a["optimum_share"] for a in agents if a.get("optimum_share") is not None]
    by_label = {b["label"]: b for b in report["baselines"]}
    ensemble = next((b for label, b in by_label.items() if label.startswith("validated ensemble")), None)
    benchmark = next(b for label, b in by_label.items() if label.startswith("benchmark"))
    optimum = next((b for label, b in by_label.items() if label.startswith("AC-OPF optimum")), None)
    row["benchmark_unsolved"] = 1.0 - benchmark["success_rate"]
    row["optimum_solved"] = optimum["success_rate"] if optimum else None
    if ensemble:
        sources = ensemble.get("decisions_by_source", {})
        row["ensemble_success"] = ensemble["success_rate"]
        row["ensemble_share"] = ensemble.get("optimum_share")
        row["fallback"] = 1.0 - sources.get("agent", 0) / max(sum(sources.values()), 1)
        row["unsafe_executed"] = ensemble.get("overflow_where_reference_feasible")
    return row


def drift_markdown(rows: list[dict]) -> str:
    head = (
        "| split | snapshots | benchmark unsolved | optimum solves | SSAC success | SSAC share of the optimum's "
        "reduction | SAC success | SAC share | ensemble success | ensemble share | ensemble fallback | executed "
        "overflows where the optimum is feasible |\n" + "|---" * 12 + "|"
    )

    def pct(v):
        return "-" if v is None else f"{100 * v:.2f} %"

    lines = [head]
    for r in rows:
        lines.append(
            f"| {r['split']} | {r['snapshots']} | {pct(r['benchmark_unsolved'])} | {pct(r['optimum_solved'])} | "
            f"{_percent_range(r['ssac_success'])} | {_range(r['ssac_share'], '.3f')} | "
            f"{_percent_range(r['sac_success'])} | "
            f"{_range(r['sac_share'], '.3f')} | {pct(r.get('ensemble_success'))} | "
            f"{'-' if r.get('ensemble_share') is None else format(r['ensemble_share'], '.3f')} | "
            f"{pct(r.get('fallback'))} | {r.get('unsafe_executed', '-')} |"
        )
    return "\n".join(lines)


def load_level_figure(points: list[tuple[float, dict]], path: Path) -> None:
    """Success and optimum share against the split's mean load level, per SSAC / SAC seed and the ensemble."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    points = sorted(points, key=lambda p: p[0])
    x = [100 * level for level, _ in points]
    fig, (ax_success, ax_share) = plt.subplots(1, 2, figsize=(10, 3.6))
    for algo, color in (("ssac", "tab:blue"), ("sac", "tab:orange")):
        n = min(len(r[f"{algo}_success"]) for _, r in points)
        for k in range(n):
            label = algo.upper() + " seeds" if k == 0 else None
            ax_success.plot(x, [100 * r[f"{algo}_success"][k] for _, r in points], color=color, alpha=0.5, label=label)
            if all(len(r[f"{algo}_share"]) > k for _, r in points):
                ax_share.plot(x, [r[f"{algo}_share"][k] for _, r in points], color=color, alpha=0.5, label=label)
    if all(r.get("ensemble_success") is not None for _, r in points):
        ax_success.plot(x, [100 * r["ensemble_success"] for _, r in points], "k-o", label="validated ensemble")
        ax_share.plot(x, [r["ensemble_share"] for _, r in points], "k-o", label="validated ensemble")
    ax_success.set(xlabel="mean load level (% of nominal)", ylabel="success (%)", title="success")
    ax_share.set(xlabel="mean load level (% of nominal)", ylabel="share", title="share of the optimum's loss reduction")
    for ax in (ax_success, ax_share):
        ax.axvspan(90, 110, color="0.9", zorder=0, label="trained on")
        ax.grid(alpha=0.3)
    ax_share.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def drift_study(
    grid: Grid,
    report_dir: str | Path,
    splits: list[DriftSplit],
    config: DatasetConfig,
    data_dir: str | Path,
    out_dir: str | Path,
    ensemble_validation: str = "all",
    ensemble_fallback: str = "oracle",
    grid_config: dict | None = None,
) -> list[dict]:
    """Evaluate ``report_dir``'s agents (and its validated ensemble) on each split (made in ``data_dir`` where
    missing) into ``out_dir/<split>/``; write ``out_dir/README.md`` (the table, the commands) and the load-level
    figure; returns the table's rows, the report's own test split first. A study already in ``out_dir`` keeps
    the rows of the splits not run now (one split can be added or run again alone). ``grid_config``: ``grid``'s
    overlay mapping, which a split taking units out (``gens_out``) rebuilds the grid from."""
    report_dir, out_dir, data_dir = Path(report_dir), Path(out_dir), Path(data_dir)
    own = report_dir / "report.json"
    if not own.is_file():
        raise InputError(f"{own}: no report there (recipes/evaluate.py writes one)")
    names = [s.name for s in splits]
    if len(set(names)) != len(names):
        raise InputError(f"drift splits: names repeat in {names}")
    splits = [split.resolve(grid, grid_config) for split in splits]
    drifted = {split.name: split.grid(grid, grid_config) for split in splits}  # every split checked before any work
    own_report = json.loads(own.read_text())
    run = {}  # split name -> its row, made now
    for split in splits:
        dataset = data_dir / f"{grid.name}_drift_{split.name}"
        meta = split_dataset(drifted[split.name], config, dataset)
        report_out = out_dir / split.name
        changed = drifted[split.name] if split.gens_out else None  # the agents decide on a changed grid
        command = (
            f"python recipes/evaluate.py runs=[{_shown(report_dir)}] out={_shown(report_out)} "
            f"dataset={_shown(dataset)} ensemble_validation={ensemble_validation} "
            f"ensemble_fallback={ensemble_fallback} save_policies=false figures=false"
            + (f" +grid={grid.name} {split.overrides(grid_config)}" if changed is not None else "")
        )
        report = make_report(
            [report_dir],
            report_out,
            dataset_path=dataset,
            save_policies=False,
            figures=False,
            ensemble_validation=ensemble_validation,
            ensemble_fallback=ensemble_fallback,
            command=command,
            grid=changed,
        )
        row = summary_row(split.name, report)
        if changed is not None:
            row["sampled"] += (
                f" Generator row(s) {split.gens_out} out of service in every snapshot (the plant kept in the agents' "
                "layout, with no reserve)."
            )
        low, high = meta["scenario"]["load_scale"]
        row["load_level"] = (low + high) / 2 if set(split.changes) == {"load_scale"} else None
        row["commands"] = [split.make_dataset_command(grid.name, config, _shown(dataset), grid_config), command]
        run[split.name] = row
    # a study already in out_dir keeps the rows of the splits not run now, in its order, the new ones after
    earlier = json.loads((out_dir / "drift.json").read_text())[1:] if (out_dir / "drift.json").is_file() else []
    kept = [run.pop(r["split"], r) for r in earlier]
    rows = [summary_row("trained distribution (the report's split)", own_report), *kept, *run.values()]
    points = [(1.0, rows[0])] + [(r["load_level"], r) for r in rows[1:] if r.get("load_level") is not None]
    commands = [c for r in rows[1:] for c in r.get("commands", [])]
    out_dir.mkdir(parents=True, exist_ok=True)
    figure = len(points) > 1
    if figure:
        load_level_figure(points, out_dir / DRIFT_FIGURE)
    lines = [
        f"# Drift study: {grid.name}",
        "",
        f"The agents of [the report]({Path('..') / 'report.md'}) and its validated ensemble, unchanged, on test "
        "splits sampled away from their training distribution. Share: of the AC optimum's loss reduction against "
        "the benchmark, on the snapshots the optimum solves; fallback: decisions the ensemble left to its "
        f"fallback ({FALLBACK_LABELS[ensemble_fallback]}; the first row's is the report's own).",
        "",
        drift_markdown(rows),
        "",
    ]
    lines += [f"- **{r['split']}**: {r['sampled']}" for r in rows[1:]]
    if figure:
        lines += ["", f"![success and share against load level]({DRIFT_FIGURE})"]
    lines += ["", "Made with:", ""] + [f"    {c}" for c in commands] + [""]
    (out_dir / "README.md").write_text("\n".join(lines))
    (out_dir / "drift.json").write_text(json.dumps(rows, indent=1, default=float))
    return rows


def drift_splits(spec) -> list[DriftSplit]:
    """``DriftSplit``s of a mapping name -> scenario changes (the recipe's ``splits``, as plain containers)."""
    return [DriftSplit(str(name), {str(k): v for k, v in dict(changes).items()}) for name, changes in spec.items()]


__all__ = ["DriftSplit", "drift_splits", "drift_study"]
