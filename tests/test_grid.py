"""Checks of the grid layer: bundled cases, MATPOWER reader errors, overlay validation, row order."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import yaml

from gridrl.grid import (
    CaseFormatError,
    GridConfigError,
    available_grids,
    build_grid,
    load_grid,
    read_matpower,
)
from gridrl.grid.matpower import BUS_AREA, BUS_I, F_BUS, GEN_BUS, PD, PMAX, QD, T_BUS
from tests.conftest import write_case

DATA = Path(__file__).resolve().parents[1] / "gridrl" / "grid" / "data"
CASE39 = DATA / "case39.m"


def _monitor_first_branch(case: Path) -> dict:
    c = read_matpower(case)
    return {
        "ties": "none",
        "flowgates": [{"name": "f", "branches": [[int(c.branch[0, F_BUS]), int(c.branch[0, T_BUS])]]}],
    }


def _base39(**extra) -> dict:
    """A valid overlay mapping on case39 of this file's own (the bundled overlay may be retuned)."""
    data = {
        "name": "t39",
        "case": "case39.m",
        "hvdc": [{"name": "hvdc_bus8", "bus": 8, "p_mw": 500.0, "poles": 2}],
        "monitored": {"ties": "all", "flowgates": [{"name": "into_area_1", "into_area": 1}]},
    }
    data.update(extra)
    return data


# ---------------------------------------------------------------------------------------------- bundled grids
def test_ieee39_sizes():
    g = load_grid("ieee39")
    assert (g.n_bus, g.n_branch, g.n_gen) == (39, 46, 10)
    assert g.n_area == 3 and g.areas.tolist() == [1, 2, 3]
    assert len(g.tie_branches) == 6
    assert g.case_path.name == "case39.m" and g.case_path.is_file()
    assert g.overlay_path is not None and g.overlay_path.name == "ieee39.yaml"
    assert g.name == "ieee39"
    assert g.base_mva == 100.0
    assert g.n_load == int(np.count_nonzero((g.case.bus[:, PD] != 0) | (g.case.bus[:, QD] != 0)))
    assert g.n_monitored >= 1 and len(g.hvdc) >= 1
    assert "ieee39" in available_grids()
    # by path to the overlay, too
    same = load_grid(g.overlay_path)
    assert (same.n_bus, same.n_branch, same.n_gen, same.n_area) == (39, 46, 10, 3)


@pytest.mark.parametrize(
    "case, sizes, n_area",
    [
        ("pglib_opf_case118_ieee.m", (118, 186, 54), 1),
        ("case_ACTIVSg2000.m", (2000, 3206, 544), 8),
    ],
)
def test_bundled_case_sizes(case, sizes, n_area):
    g = build_grid({"name": "x", "case": case, "monitored": _monitor_first_branch(DATA / case)}, require_hvdc=False)
    assert (g.n_bus, g.n_branch, g.n_gen) == sizes
    assert g.n_area == n_area
    assert g.case_path.name == case


def test_activsg2000_ties():
    g = build_grid({"name": "a2k", "case": "case_ACTIVSg2000.m"}, require_hvdc=False)
    assert len(g.tie_branches) == 131 and g.n_monitored == 131
    assert all(g.bus_area[g.branch_from_bus[t]] != g.bus_area[g.branch_to_bus[t]] for t in g.tie_branches)


def test_one_area_case_without_flowgate_is_rejected_clearly():
    with pytest.raises(GridConfigError, match="nothing is monitored"):
        load_grid(DATA / "pglib_opf_case118_ieee.m")


def test_unknown_grid_name_lists_available_ones():
    with pytest.raises(GridConfigError) as info:
        load_grid("ieee999")
    msg = str(info.value)
    assert "ieee999" in msg
    for name in available_grids():
        assert name in msg


def test_missing_case_file():
    with pytest.raises(GridConfigError, match="no_such_case.m"):
        build_grid({"name": "x", "case": "no_such_case.m"})
    with pytest.raises(FileNotFoundError, match="nope.m"):
        read_matpower("/tmp/definitely/nope.m")


# ---------------------------------------------------------------------------------------------- malformed .m
def _mangle(tmp_path: Path, name: str, fn) -> Path:
    path = tmp_path / name
    path.write_text(fn(CASE39.read_text()))
    return path


def _drop_block_end(text: str, block: str) -> str:
    return re.sub(rf"(mpc\.{block} = \[.*?)\n\];", r"\1\n", text, count=1, flags=re.S)


def _edit_first_row(text: str, block: str, fn) -> str:
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(f"mpc.{block} = ["))
    lines[start + 1] = fn(lines[start + 1])
    return "\n".join(lines) + "\n"


MALFORMED = {
    "unterminated_bus": (lambda t: _drop_block_end(t, "bus"), r"mpc\.bus = \[ is never closed"),
    "unterminated_last": (lambda t: _drop_block_end(t, "gencost"), r"mpc\.gencost = \[ is never closed"),
    "non_number": (
        lambda t: _edit_first_row(t, "gen", lambda r: r.replace("250", "25O", 1)),
        r"mpc\.gen holds a non-number",
    ),
    "ragged_first_row": (
        lambda t: _edit_first_row(t, "branch", lambda r: r.rstrip().rstrip(";").rsplit(None, 1)[0] + ";"),
        r"mpc\.branch row 1 has 12 columns, the other rows have 13",
    ),
    "ragged_row": (
        lambda t: t.replace("\t3\t18\t0.0011", "\t3\t18\t0.0011\t0.5", 1),
        r"mpc\.branch row 7 has 14 columns, the other rows have 13",
    ),
    "missing_gen": (lambda t: re.sub(r"mpc\.gen = \[.*?\];", "", t, count=1, flags=re.S), r"no 'mpc\.gen"),
    "missing_base": (lambda t: t.replace("mpc.baseMVA = 100;", ""), "baseMVA"),
    "too_few_columns": (
        lambda t: re.sub(
            r"(mpc\.bus = \[)(.*?)(\];)",
            lambda m: m.group(1) + "\n\t1\t1\t0\t0;\n" + m.group(3),
            t,
            count=1,
            flags=re.S,
        ),
        r"mpc\.bus has 4 columns",
    ),
}


@pytest.mark.parametrize("kind", sorted(MALFORMED))
def test_malformed_case_raises_case_format_error_naming_the_file(tmp_path, kind):
    fn, pattern = MALFORMED[kind]
    path = _mangle(tmp_path, f"{kind}.m", fn)
    with pytest.raises(CaseFormatError, match=pattern) as info:
        read_matpower(path)
    assert str(path.resolve()) in str(info.value) or str(path) in str(info.value)
    # the same error, unchanged, through the grid loaders
    with pytest.raises(CaseFormatError, match=pattern):
        load_grid(path)
    with pytest.raises(CaseFormatError, match=re.escape(str(path))):
        build_grid(_base39(case=str(path)))


@pytest.mark.parametrize("kind, marker", [("non_number", "25O"), ("ragged_row", "0.0011\t0.5")])
def test_row_errors_name_the_line(tmp_path, kind, marker):
    path = _mangle(tmp_path, f"{kind}.m", MALFORMED[kind][0])
    line = next(i for i, text in enumerate(path.read_text().splitlines(), 1) if marker in text)
    with pytest.raises(CaseFormatError, match=rf"{re.escape(str(path))}:{line}:"):
        read_matpower(path)


def test_case_format_error_is_a_value_error():
    assert issubclass(CaseFormatError, ValueError) and issubclass(GridConfigError, ValueError)


def test_reader_ignores_comments_and_cell_arrays(tmp_path):
    text = CASE39.read_text()
    text = text.replace("mpc.gen = [", "mpc.gen = [ % units: MW\n% a comment line inside the block", 1)
    text += "\nmpc.bus_name = {\n\t'Bus 1';\n\t'Bus [2]';\n};\n"
    c = read_matpower(_mangle(tmp_path, "commented.m", lambda _: text))
    ref = read_matpower(CASE39)
    np.testing.assert_array_equal(c.gen, ref.gen)
    np.testing.assert_array_equal(c.bus, ref.bus)


# ---------------------------------------------------------------------------------------------- overlay
def _write_overlay(tmp_path: Path, data: dict, name: str = "bad.yaml") -> Path:
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data))
    return path


BAD_OVERLAYS = {
    "unknown_hvdc_bus": (dict(hvdc=[{"name": "h", "bus": 999, "p_mw": 100.0}]), ["hvdc[0].bus", "999"]),
    "unknown_area_bus": (dict(areas={1: ["1-38"], 2: [39, 4000]}), ["areas.2", "4000"]),
    "unknown_controllable_bus": (dict(controllable_loads={"buses": [3, 777]}), ["controllable_loads.buses", "777"]),
    "unknown_flowgate_branch": (
        dict(monitored={"ties": "all", "flowgates": [{"name": "fg_x", "branches": [[1, 2], [1, 39], [1, 20]]}]}),
        ["flowgate 'fg_x'", "branches[2]", "1-20"],
    ),
    "flowgate_without_branches": (
        dict(monitored={"ties": "all", "flowgates": [{"name": "empty_fg", "branches": []}]}),
        ["flowgate 'empty_fg'", "no branches"],
    ),
    "flowgate_without_any_key": (
        dict(monitored={"ties": "none", "flowgates": [{"name": "bare"}]}),
        ["flowgate 'bare'", "no branches"],
    ),
    "unknown_top_level_key": (dict(hvcd=[{"bus": 8, "p_mw": 100.0}]), ["hvcd"]),
    "unknown_area_for_flowgate": (
        dict(monitored={"ties": "all", "flowgates": [{"name": "fa", "into_area": 9}]}),
        ["flowgate 'fa'", "unknown area 9"],
    ),
    "unknown_circuit": (
        dict(monitored={"ties": "none", "flowgates": [{"name": "fc", "branches": [[1, 2, 2]]}]}),
        ["flowgate 'fc'", "circuit 2"],
    ),
    "bad_limit_rule": (dict(limits={"rule": "thermal"}), ["limits.rule", "thermal"]),
    "bad_scenario_key": (dict(scenario={"load_scal": [0.9, 1.1]}), ["scenario", "load_scal"]),
    "bad_droop": (dict(droop_pu=[0.05] * 3), ["droop_pu"]),
    "negative_hvdc": (dict(hvdc=[{"name": "hneg", "bus": 8, "p_mw": -10.0}]), ["hvdc[0]", "p_mw"]),
    "unknown_plant_gen": (dict(plants={"p1": [1, 2], "p2": [11]}), ["plants.p2", "11"]),
}


@pytest.mark.parametrize("kind", sorted(BAD_OVERLAYS))
def test_bad_overlay_names_file_and_item(tmp_path, kind):
    extra, needles = BAD_OVERLAYS[kind]
    data = _base39(**extra)
    data["case"] = str(CASE39)
    # from a mapping: the message names the item
    with pytest.raises(GridConfigError) as info:
        build_grid(data)
    for needle in needles:
        assert needle in str(info.value), (needle, str(info.value))
    # from a file: the message also names the file
    path = _write_overlay(tmp_path, data, f"{kind}.yaml")
    with pytest.raises(GridConfigError) as info:
        load_grid(path)
    assert str(path) in str(info.value)
    for needle in needles:
        assert needle in str(info.value), (needle, str(info.value))


def test_unknown_key_is_rejected_before_the_case_is_read(tmp_path):
    """Cheap checks first: a typo in the overlay is reported even when the case is broken too."""
    broken = _mangle(tmp_path, "broken.m", MALFORMED["non_number"][0])
    with pytest.raises(GridConfigError, match="hvcd"):
        build_grid(_base39(case=str(broken), hvcd=[]))


def test_overlay_case_resolves_relative_to_the_overlay(tmp_path):
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "my39.m").write_text(CASE39.read_text())
    path = _write_overlay(tmp_path / "sub", _base39(case="my39.m"), "my39.yaml")
    g = load_grid(path)
    assert g.case_path == (tmp_path / "sub" / "my39.m").resolve()
    assert g.overlay_path == path.resolve()


def test_islanded_network_is_rejected(tmp_path):
    c = read_matpower(CASE39)
    lone = c.bus[-1].copy()
    lone[BUS_I], lone[1], lone[PD], lone[QD] = 40, 1, 10.0, 2.0  # a PQ bus with a load and no branch
    path = write_case(tmp_path / "island39.m", c.base_mva, np.vstack([c.bus, lone]), c.gen, c.branch)
    with pytest.raises(GridConfigError) as info:
        build_grid(_base39(case=str(path)))
    msg = str(info.value)
    assert "islanded" in msg and "40" in msg and "island39.m" in msg
    # two buses cut off together (a branch between them, none to the rest)
    other = lone.copy()
    other[BUS_I] = 41
    br = c.branch[0].copy()
    br[F_BUS], br[T_BUS] = 40, 41
    path2 = write_case(
        tmp_path / "island39b.m", c.base_mva, np.vstack([c.bus, lone, other]), c.gen, np.vstack([c.branch, br])
    )
    with pytest.raises(GridConfigError, match=r"2 bus\(es\).*\[40, 41\]"):
        build_grid(_base39(case=str(path2)))
    # an isolated bus (type 4) is allowed
    iso = lone.copy()
    iso[1], iso[PD], iso[QD] = 4, 0.0, 0.0
    path3 = write_case(tmp_path / "isolated39.m", c.base_mva, np.vstack([c.bus, iso]), c.gen, c.branch)
    assert build_grid(_base39(case=str(path3))).n_bus == 40


def test_out_of_service_branch_can_island(tmp_path):
    c = read_matpower(CASE39)
    branch = c.branch.copy()
    radial = np.flatnonzero((branch[:, F_BUS] == 2) & (branch[:, T_BUS] == 30))  # generator 30's only link
    assert len(radial) == 1
    branch[radial, 10] = 0
    path = write_case(tmp_path / "open39.m", c.base_mva, c.bus, c.gen, branch)
    with pytest.raises(GridConfigError, match=r"islanded.*30"):
        build_grid(_base39(case=str(path)))


def test_hvdc_larger_than_reserve_is_rejected(tmp_path):
    c = read_matpower(CASE39)
    gen = c.gen.copy()
    gen[:, PMAX] *= 0.8  # 5894 MW of capacity for 6254 MW of demand
    path = write_case(tmp_path / "short39.m", c.base_mva, c.bus, gen, c.branch)
    demand, capacity = c.bus[:, PD].sum(), gen[:, PMAX].sum()
    reserve_if_500 = capacity - (demand - 500.0)
    assert reserve_if_500 < 500.0
    with pytest.raises(GridConfigError) as info:
        build_grid(_base39(case=str(path)))
    msg = str(info.value)
    assert "hvdc_bus8" in msg and "reserve" in msg and "500" in msg
    # The rule: reserve = capacity - (demand - all HVDC), as the infeeds displace generation. With a
    # single infeed that holds whenever capacity >= demand: on the real case39 (7367 MW of capacity
    # for 6254 MW of demand) even a 3000 MW infeed is accepted.
    assert build_grid(_base39(hvdc=[{"name": "big", "bus": 8, "p_mw": 3000.0}])).hvdc[0].p_mw == 3000.0
    # two infeeds: each must fit in what the other leaves
    with pytest.raises(GridConfigError, match="'h_b'"):
        build_grid(
            _base39(
                case=str(path),
                hvdc=[{"name": "h_a", "bus": 4, "p_mw": 100.0}, {"name": "h_b", "bus": 8, "p_mw": 400.0}],
            )
        )


# ---------------------------------------------------------------------------------------------- row order
def test_grid_arrays_follow_case_row_order(tmp_path):
    c = read_matpower(CASE39)
    rng = np.random.default_rng(11)
    pb, pg, pbr = rng.permutation(39), rng.permutation(10), rng.permutation(46)
    path = write_case(tmp_path / "shuffled39.m", c.base_mva, c.bus[pb], c.gen[pg], c.branch[pbr])
    g = build_grid(_base39(case=str(path)))
    ref = build_grid(_base39())
    assert g.case_path == path.resolve()
    np.testing.assert_array_equal(g.bus_numbers, c.bus[pb, BUS_I].astype(int))
    np.testing.assert_array_equal(g.case.gen, c.gen[pg])
    np.testing.assert_array_equal(g.case.branch, c.branch[pbr])
    np.testing.assert_array_equal(g.bus_area, c.bus[pb, BUS_AREA].astype(int))
    np.testing.assert_array_equal(g.bus_numbers[g.gen_bus], g.case.gen[:, GEN_BUS].astype(int))
    np.testing.assert_array_equal(g.bus_numbers[g.branch_from_bus], g.case.branch[:, F_BUS].astype(int))
    np.testing.assert_array_equal(g.bus_numbers[g.branch_to_bus], g.case.branch[:, T_BUS].astype(int))
    # loads: the buses with demand, in (shuffled) bus-row order
    assert np.all(np.diff(g.load_bus) > 0)
    np.testing.assert_array_equal(g.load_p_mw, g.case.bus[g.load_bus, PD])
    assert sorted(g.bus_numbers[g.load_bus]) == sorted(ref.bus_numbers[ref.load_bus])
    # betas follow the gen rows
    np.testing.assert_allclose(g.gen_beta_mw_per_hz, ref.gen_beta_mw_per_hz[pg])
    # the same physical tie-lines, flowgate and HVDC bus
    ties = lambda grid: sorted(
        (int(grid.case.branch[k, F_BUS]), int(grid.case.branch[k, T_BUS])) for k in grid.tie_branches
    )
    assert ties(g) == ties(ref)
    fg = lambda grid: sorted(
        (int(grid.case.branch[k, F_BUS]), int(grid.case.branch[k, T_BUS]), int(s))
        for m in grid.monitored
        if m.kind == "flowgate"
        for k, s in zip(m.branches, m.signs)
    )
    assert fg(g) == fg(ref)
    assert g.bus_numbers[g.hvdc[0].bus] == 8
    # plants per bus: the same generator buses
    names = lambda grid: sorted(grid.plant_names)
    assert names(g) == names(ref)
    np.testing.assert_array_equal(g.bus_row([8, 1]), [int(np.flatnonzero(c.bus[pb, BUS_I] == b)[0]) for b in (8, 1)])
    with pytest.raises(KeyError, match="unknown bus number 99"):
        g.bus_row([99])


def test_out_of_service_unit_keeps_its_plant_only_when_asked():
    """A unit taken out removes its plant from the action layout, unless ``keep_plants``: then the plant stays,
    with no reserve (eq. 18 moves it by nothing), and the grid keeps the observation and action sizes of the
    case as it was, while its fingerprint changes (a changed grid)."""
    from gridrl.envs.frequency_env import apply_redispatch, observation_size
    from gridrl.scenarios.dataset import grid_fingerprint
    from gridrl.scenarios.problem import ControlProblem

    base = build_grid(_base39(), DATA / "t39.yaml")
    dropped = build_grid(_base39(out_of_service={"gens": [3]}), DATA / "t39.yaml")
    kept = build_grid(_base39(out_of_service={"gens": [3], "keep_plants": True}), DATA / "t39.yaml")
    assert dropped.n_plant == base.n_plant - 1 and kept.n_plant == base.n_plant
    assert kept.plant_names == base.plant_names and observation_size(kept) == observation_size(base)
    plant = int(kept.plant_of_gen[2])
    assert not kept.gen_in_service[2] and kept.gen_p_max_mw[2] == 0.0 and list(kept.plants[plant]) == [2]
    problem = ControlProblem(kept)
    assert grid_fingerprint(problem) != grid_fingerprint(ControlProblem(base))
    setpoint = problem.nominal.gen_p_mw[None]
    action = np.zeros((1, kept.n_plant))
    action[0, plant] = 1.0  # all of the plant's up-reserve: it has none
    moved, _ = apply_redispatch(
        problem, action, setpoint, problem.nominal.load_p_mw[None], np.zeros((1, kept.n_load)), mode="reserve_share"
    )
    assert np.array_equal(moved, setpoint)
