"""Bad grid inputs: each is refused while loading with a one-line error naming the file and the key/row.

One table: (description, how to build the bad input, expected exception, regex of the message after
the file and its ``:line``). Each builder writes its input under ``tmp_path`` and returns (the call that must fail,
the file the message must start with, or the "overlay of <name>" label for a mapping).
"""

from __future__ import annotations

import copy
import os
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

from gridrl.grid import CaseFormatError, GridConfigError, build_grid, load_grid, read_matpower
from gridrl.grid.matpower import BR_STATUS, BR_X, BUS_I, BUS_TYPE, PMAX, VM
from tests.conftest import write_case

ROOT = Path(__file__).resolve().parents[1]
CASE39 = ROOT / "gridrl" / "grid" / "data" / "case39.m"
IEEE39 = yaml.safe_load((ROOT / "gridrl" / "conf" / "grid" / "ieee39.yaml").read_text())


# ---------------------------------------------------------------------------------------------- builders
def overlay(edit):
    """The bundled ieee39 overlay, edited by ``edit(data)``, written to tmp_path/bad.yaml; load_grid(it)."""

    def build(tmp_path: Path):
        data = copy.deepcopy(IEEE39)
        edit(data)
        path = tmp_path / "bad.yaml"
        path.write_text(yaml.safe_dump(data, sort_keys=False))
        return (lambda: load_grid(path)), str(path)

    return build


def mapping(edit):
    """The ieee39 overlay as a mapping for build_grid (no file): the message starts with 'overlay of ieee39'."""

    def build(tmp_path: Path):
        data = copy.deepcopy(IEEE39)
        edit(data)
        return (lambda: build_grid(data)), "overlay of ieee39"

    return build


def case(edit, name: str = "bad.m"):
    """case39's matrices, edited by ``edit(base, bus, gen, branch)`` (returns base), written with
    write_case; load_grid of the .m path."""

    def build(tmp_path: Path):
        c = read_matpower(CASE39)
        bus, gen, branch = c.bus.copy(), c.gen.copy(), c.branch.copy()
        base = edit(c.base_mva, bus, gen, branch)
        path = write_case(tmp_path / name, base, bus, gen, branch)
        return (lambda: load_grid(path)), str(path)

    return build


def case_text(edit):
    """case39.m's text edited by ``edit(text)``; load_grid of the .m path."""

    def build(tmp_path: Path):
        path = tmp_path / "bad.m"
        path.write_text(edit(CASE39.read_text()))
        return (lambda: load_grid(path)), str(path)

    return build


def case_and_overlay(edit_case, edit_overlay):
    """An edited case39 (bad.m) next to an edited ieee39 overlay (bad.yaml, case: bad.m)."""

    def build(tmp_path: Path):
        c = read_matpower(CASE39)
        bus, gen, branch = c.bus.copy(), c.gen.copy(), c.branch.copy()
        edit_case(bus, gen, branch)
        write_case(tmp_path / "bad.m", c.base_mva, bus, gen, branch)
        data = copy.deepcopy(IEEE39)
        data["case"] = "bad.m"
        edit_overlay(data)
        path = tmp_path / "bad.yaml"
        path.write_text(yaml.safe_dump(data, sort_keys=False))
        return (lambda: load_grid(path)), str(path)

    return build


def radial_case_with_outages(tmp_path: Path):
    """A 3-bus radial case (every branch islands) whose overlay asks for line outages."""
    bus = np.array(
        [
            [1, 3, 0, 0, 0, 0, 1, 1, 0, 345, 1, 1.1, 0.9],
            [2, 1, 100, 20, 0, 0, 1, 1, 0, 345, 1, 1.1, 0.9],
            [3, 1, 100, 20, 0, 0, 1, 1, 0, 345, 1, 1.1, 0.9],
        ],
        dtype=float,
    )
    gen = np.array([[1, 200, 0, 100, -100, 1, 100, 1, 500, 0]], dtype=float)
    branch = np.array([[1, 2, 0.01, 0.1, 0, 0, 0, 0, 0, 0, 1], [2, 3, 0.01, 0.1, 0, 0, 0, 0, 0, 0, 1]], dtype=float)
    write_case(tmp_path / "radial3.m", 100.0, bus, gen, branch)
    data = {
        "name": "radial3",
        "case": "radial3.m",
        "hvdc": [{"name": "h", "bus": 3, "p_mw": 50.0}],
        "monitored": {"ties": "none", "flowgates": [{"name": "f12", "branches": [[1, 2]]}]},
        "scenario": {"line_outage_probability": 0.1},
    }
    path = tmp_path / "radial3.yaml"
    path.write_text(yaml.safe_dump(data))
    return (lambda: load_grid(path)), str(path)


def bare_case(tmp_path: Path):
    """case39 copied to my_case.m, loaded without any overlay."""
    path = tmp_path / "my_case.m"
    shutil.copy(CASE39, path)
    return (lambda: load_grid(str(path))), str(path)


def relative_case_only_in_cwd(tmp_path: Path):
    """The overlay says case: only_here.m; that file is in the cwd but not next to the overlay."""
    (tmp_path / "conf").mkdir()
    (tmp_path / "cwd").mkdir()
    shutil.copy(CASE39, tmp_path / "cwd" / "only_here.m")
    data = copy.deepcopy(IEEE39)
    data["case"] = "only_here.m"
    path = tmp_path / "conf" / "bad.yaml"
    path.write_text(yaml.safe_dump(data))
    os.chdir(tmp_path / "cwd")
    return (lambda: load_grid(path)), str(path)


def _set(path: str, value):
    """An overlay edit setting a dotted key ('hvdc.0.p_mw') to ``value``."""
    keys = path.split(".")

    def edit(data):
        node = data
        for k in keys[:-1]:
            node = node[int(k)] if isinstance(node, list) else node.setdefault(k, {})
        node[int(keys[-1]) if isinstance(node, list) else keys[-1]] = value

    return edit


def _cell(array: str, row: int, col: int, value: float):
    """A case edit setting ``array[row, col]`` (0-based) to ``value``."""

    def edit(base, bus, gen, branch):
        {"bus": bus, "gen": gen, "branch": branch}[array][row, col] = value
        return base

    return edit


def _base(value: float):
    return lambda base, bus, gen, branch: value


def _bus(fn):
    def edit(base, bus, gen, branch):
        fn(bus)
        return base

    return edit


def _branch_out(f: int, t: int):
    def edit(bus, gen, branch):
        branch[(branch[:, 0] == f) & (branch[:, 1] == t), BR_STATUS] = 0

    return edit


def _drop(key: str):
    return lambda data: data.pop(key)


# ---------------------------------------------------------------------------------------------- the table
BAD_INPUTS = [
    # 1. limits
    (
        "negative limit margin",
        overlay(_set("limits.margin_mw", -5)),
        GridConfigError,
        r"limits\.margin_mw: expected a number >= 0, got -5",
    ),
    (
        "rating rule with scale 0",
        overlay(_set("limits", {"rule": "rating", "scale": 0})),
        GridConfigError,
        r"limits\.scale: expected a number > 0, got 0",
    ),
    # 2. probabilities, fractions, load scale
    (
        "monopole probability 1.5",
        overlay(_set("scenario.monopole_probability", 1.5)),
        GridConfigError,
        r"scenario\.monopole_probability: expected a number in \[0, 1\], got 1\.5",
    ),
    (
        "line outage probability -0.1",
        overlay(_set("scenario.line_outage_probability", -0.1)),
        GridConfigError,
        r"scenario\.line_outage_probability: expected a number in \[0, 1\], got -0\.1",
    ),
    (
        "max shed fraction 2",
        overlay(_set("controllable_loads.max_shed_fraction", 2)),
        GridConfigError,
        r"controllable_loads\.max_shed_fraction: expected a number in \[0, 1\], got 2",
    ),
    (
        "load scale with one number",
        overlay(_set("scenario.load_scale", [0.9])),
        GridConfigError,
        r"scenario\.load_scale: expected \[low, high\]",
    ),
    (
        "load scale with a word",
        overlay(_set("scenario.load_scale", ["low", 1.1])),
        GridConfigError,
        r"scenario\.load_scale\[0\]: expected a number > 0, got 'low'",
    ),
    (
        "load scale low > high",
        overlay(_set("scenario.load_scale", [1.2, 1.0])),
        GridConfigError,
        r"scenario\.load_scale: expected \[low, high\] with low <= high",
    ),
    # out_of_service: what the overlay takes out of service in the case
    (
        "out-of-service branch unknown",
        overlay(_set("out_of_service", {"branches": [[2, 99]]})),
        GridConfigError,
        r"out_of_service\.branches\[0\]: unknown branch 2-99",
    ),
    (
        "out-of-service branch islands the network",
        overlay(_set("out_of_service", {"branches": [[2, 3], [2, 30]]})),
        GridConfigError,
        r"out_of_service\.branches: their outage islands the network \(bus \[30\] cut off\)",
    ),
    (
        "out-of-service branch listed twice",
        overlay(_set("out_of_service", {"branches": [[2, 3], [3, 2]]})),
        GridConfigError,
        r"out_of_service\.branches\[1\]: branch 2-3 \(row 3 of mpc\.branch\) is listed twice",
    ),
    (
        "out-of-service generator row beyond the case",
        overlay(_set("out_of_service", {"gens": [11]})),
        GridConfigError,
        r"out_of_service\.gens\[0\]: generator row 11, but case39\.m has 10",
    ),
    (
        "out-of-service generator row 0",
        overlay(_set("out_of_service", {"gens": [0]})),
        GridConfigError,
        r"out_of_service\.gens\[0\]: expected an integer >= 1, got 0",
    ),
    (
        "out-of-service keep_plants not a flag",
        overlay(_set("out_of_service", {"gens": [3], "keep_plants": "yes"})),
        GridConfigError,
        r"out_of_service\.keep_plants must be true or false, got 'yes'",
    ),
    (
        "out-of-service unknown key",
        overlay(_set("out_of_service", {"lines": [[2, 3]]})),
        GridConfigError,
        r"out_of_service: unknown key",
    ),
    # 3. NaN / Inf in the case's numeric blocks
    ("NaN in bus VM", case(_cell("bus", 4, VM, np.nan)), CaseFormatError, r"mpc\.bus row 5, column 8 \(VM\) is nan"),
    (
        "Inf in gen PMAX",
        case(_cell("gen", 2, PMAX, np.inf)),
        CaseFormatError,
        r"mpc\.gen row 3, column 9 \(PMAX\) is inf",
    ),
    (
        "-Inf in branch BR_X",
        case(_cell("branch", 6, BR_X, -np.inf)),
        CaseFormatError,
        r"mpc\.branch row 7, column 4 \(BR_X\) is -inf",
    ),
    (
        "Inf in gencost",
        case_text(lambda t: t.replace("\t2\t0\t0\t3\t0.01\t0.3\t0.2;", "\t2\t0\t0\t3\tInf\t0.3\t0.2;", 1)),
        CaseFormatError,
        r"mpc\.gencost row 1, column 5 \(COST\[1\]\) is inf",
    ),
    # 4. baseMVA
    ("baseMVA 0", case(_base(0.0)), CaseFormatError, r"mpc\.baseMVA must be a finite number > 0, got 0\.0"),
    ("baseMVA NaN", case(_base(float("nan"))), CaseFormatError, r"mpc\.baseMVA must be a finite number > 0, got nan"),
    # 5. duplicate bus numbers
    (
        "duplicate bus number 5",
        case(_cell("bus", 9, BUS_I, 5)),
        CaseFormatError,
        r"mpc\.bus: duplicate bus number\(s\) \[5\] \(bus 5 is in rows \[5, 10\]\)",
    ),
    # 6. reference bus, bus types
    (
        "no reference bus",
        case(_cell("bus", 30, BUS_TYPE, 2)),
        CaseFormatError,
        r"mpc\.bus has no reference bus \(BUS_TYPE 3\)",
    ),
    (
        "two reference buses",
        case(_cell("bus", 29, BUS_TYPE, 3)),
        CaseFormatError,
        r"mpc\.bus has 2 reference buses \(BUS_TYPE 3\): buses \[30, 31\]",
    ),
    (
        "bus type 5",
        case(_cell("bus", 0, BUS_TYPE, 5)),
        CaseFormatError,
        r"mpc\.bus row 1 \(bus 1\), column 2 \(BUS_TYPE\): 5 is not a bus type",
    ),
    # 7. outage candidates
    (
        "outage candidate that islands",
        overlay(_set("scenario.outage_candidates", [[2, 30]])),
        GridConfigError,
        (
            r"scenario\.outage_candidates\[0\]: branch 2-30 \(row 5 of mpc\.branch\): its outage islands the network "
            r"\(bus \[30\] would be cut off\)"
        ),
    ),
    (
        "outage candidate that is monitored",
        overlay(_set("scenario.outage_candidates", [[1, 2], [3, 4]])),
        GridConfigError,
        r"scenario\.outage_candidates\[1\]: branch 3-4 \(row 6 of mpc\.branch\) is monitored \(tie 'tie_3_4'\)",
    ),
    (
        "outage candidate out of service",
        case_and_overlay(_branch_out(1, 2), _set("scenario.outage_candidates", [[2, 1]])),
        GridConfigError,
        r"scenario\.outage_candidates\[0\]: branch 1-2 \(row 1 of mpc\.branch\) is out of service",
    ),
    (
        "line outages but no candidate",
        radial_case_with_outages,
        GridConfigError,
        r"scenario\.line_outage_probability is 0\.1 but no branch can be taken out",
    ),
    # 8. non-numeric or out-of-range numbers
    (
        "frequency_hz: abc",
        overlay(_set("frequency_hz", "abc")),
        GridConfigError,
        r"frequency_hz: expected a number > 0, got 'abc'",
    ),
    (
        "frequency_hz: 0",
        overlay(_set("frequency_hz", 0)),
        GridConfigError,
        r"frequency_hz: expected a number > 0, got 0",
    ),
    (
        "hvdc[0].p_mw: lots",
        overlay(_set("hvdc.0.p_mw", "lots")),
        GridConfigError,
        r"hvdc\[0\]\.p_mw: expected a number > 0, got 'lots'",
    ),
    (
        "hvdc[0].poles: 1.5",
        overlay(_set("hvdc.0.poles", 1.5)),
        GridConfigError,
        r"hvdc\[0\]\.poles: expected an integer >= 1, got 1\.5",
    ),
    ("droop_pu: x", overlay(_set("droop_pu", "x")), GridConfigError, r"droop_pu: expected a number > 0, got 'x'"),
    (
        "droop_pu: .inf",
        overlay(_set("droop_pu", float("inf"))),
        GridConfigError,
        r"droop_pu: expected a number > 0, got inf",
    ),
    (
        "gen_p_mw: 5",
        overlay(_set("gen_p_mw", 5)),
        GridConfigError,
        r"gen_p_mw must be a list of MW, one per generator row, got 5",
    ),
    (
        "gen_p_mw: three values",
        overlay(_set("gen_p_mw", [100.0, 100.0, 100.0])),
        GridConfigError,
        r"gen_p_mw: expected one value per generator \(10 in case39\.m\), got a list of 3",
    ),
    (
        "gen_p_mw above a unit's Pmax",
        overlay(_set("gen_p_mw", [1.0e6] * 10)),
        GridConfigError,
        r"gen_p_mw\[0\] = 1e\+06 MW is outside generator row 1's limits \[0, 1040\] MW",
    ),
    (
        "hvdc_displaces: region",
        overlay(_set("hvdc_displaces", "region")),
        GridConfigError,
        r"hvdc_displaces must be one of \['area', 'system', 'none'\], got 'region'",
    ),
    (
        "load_damping: [1]",
        overlay(_set("load_damping", [1])),
        GridConfigError,
        r"load_damping: expected a number >= 0, got \[1\]",
    ),
    (
        "margin_mw: a",
        overlay(_set("limits.margin_mw", "a")),
        GridConfigError,
        r"limits\.margin_mw: expected a number >= 0, got 'a'",
    ),
    (
        "flowgate bus number: x",
        overlay(_set("monitored.flowgates", [{"name": "fx", "branches": [["x", 2]]}])),
        GridConfigError,
        r"flowgate 'fx'\.branches\[0\]\[0\]: expected an integer, got 'x'",
    ),
    (
        "frequency_hz: abc (mapping)",
        mapping(_set("frequency_hz", "abc")),
        GridConfigError,
        r"frequency_hz: expected a number > 0, got 'abc'",
    ),
    # 9. no HVDC infeed
    (
        "bare .m without overlay",
        bare_case,
        GridConfigError,
        (
            r"no HVDC infeed: the disturbance is an HVDC block, so the overlay must list at least one under 'hvdc:'.*"
            r"write it in my_case\.yaml next to the case or pass overlay=\.\.\."
        ),
    ),
    ("overlay without hvdc", overlay(_drop("hvdc")), GridConfigError, r"hvdc: no HVDC infeed"),
    # 10. relative case paths: the overlay's folder, not the cwd
    (
        "case only in the cwd",
        relative_case_only_in_cwd,
        GridConfigError,
        r"case: file 'only_here\.m' not found \(looked in \[.*conf/only_here\.m', .*data/only_here\.m'\]\)",
    ),
]


@pytest.mark.parametrize("description, build, exc_type, pattern", BAD_INPUTS, ids=[row[0] for row in BAD_INPUTS])
def test_bad_input_is_refused_at_load_naming_file_and_key(tmp_path, monkeypatch, description, build, exc_type, pattern):
    monkeypatch.chdir(tmp_path)  # a builder may chdir; monkeypatch restores the cwd
    call, where = build(tmp_path)
    with pytest.raises(exc_type) as info:
        call()
    msg = str(info.value)
    assert "\n" not in msg, msg
    assert msg.startswith(where), (where, msg)
    assert re.match(rf"(:\d+)?: {pattern}", msg[len(where) :]), (pattern, msg)  # file[:line]: key ...


def test_user_grid_in_its_own_folder_loads_from_another_cwd(tmp_path, monkeypatch):
    """case39.m and my_grid.yaml (case: case39.m) in tmp/mygrid; run from tmp/elsewhere, which holds a
    broken case39.m: the overlay's folder wins over the cwd."""
    folder = tmp_path / "mygrid"
    folder.mkdir()
    shutil.copy(CASE39, folder / "case39.m")
    data = copy.deepcopy(IEEE39)
    data.update(name="my_grid", case="case39.m")
    (folder / "my_grid.yaml").write_text(yaml.safe_dump(data))
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (elsewhere / "case39.m").write_text("this is not a MATPOWER file\n")
    monkeypatch.chdir(elsewhere)
    g = load_grid(str(tmp_path / "mygrid" / "my_grid.yaml"))
    assert g.name == "my_grid"
    assert g.case_path == (folder / "case39.m").resolve()
    assert g.overlay_path == (folder / "my_grid.yaml").resolve()
    assert (g.n_bus, g.n_branch, g.n_gen, len(g.hvdc)) == (39, 46, 10, 1)


def test_grid_without_hvdc_only_on_request(tmp_path):
    path = tmp_path / "my_case.m"
    shutil.copy(CASE39, path)
    g = load_grid(path, require_hvdc=False)
    assert g.hvdc == () and g.n_bus == 39


def test_outage_candidates_follow_the_grid(tmp_path):
    """Explicit candidates are kept in order; the default ones are the in-service, non-monitored,
    non-islanding branches (none of the radial ones, such as 2-30)."""
    data = copy.deepcopy(IEEE39)
    data["scenario"]["outage_candidates"] = [[2, 3], [25, 2]]
    g = build_grid(data)
    assert g.outage_candidate_rows().tolist() == [2, 3]
    g = load_grid("ieee39")
    default = set(g.outage_candidate_rows().tolist())
    assert default and not default & set(g.monitored_branches.tolist())
    assert 4 not in default and g.islanding_branches[4]  # branch 2-30, generator 30's only link


def test_out_of_service_changes_the_grid_not_its_layout():
    """A branch the overlay takes out is out in the grid's case (another fingerprint, the same observation and
    action layout), never an outage candidate, and the grid's power flow solves without it."""
    from gridrl.envs import observation_size
    from gridrl.scenarios.dataset import grid_fingerprint
    from gridrl.scenarios.problem import ControlProblem

    base = load_grid("ieee39")
    data = copy.deepcopy(IEEE39)
    data["out_of_service"] = {"branches": [[2, 3]]}
    changed = build_grid(data)
    assert changed.case.branch[2, BR_STATUS] == 0 and base.case.branch[2, BR_STATUS] == 1
    assert 2 not in changed.outage_candidate_rows().tolist() and 2 in base.outage_candidate_rows().tolist()
    assert (observation_size(changed), changed.n_plant) == (observation_size(base), base.n_plant)
    problem = ControlProblem(changed)
    assert grid_fingerprint(problem) != grid_fingerprint(ControlProblem(base))
    nominal = problem.nominal.result
    assert nominal.converged[0] and nominal.branch_p_from_mw[0, 2] == 0.0
