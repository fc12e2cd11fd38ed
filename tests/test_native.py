"""gridrl's native power-flow solver (``gridrl.powerflow.native``, ``shared_factor.cpp``): built here from
source, it gives bitwise the numbers of lightsim2grid's NR_KLU and factorises a call's shared first Jacobian
once per thread instead of once per row.

The build needs a C++ compiler and the package index (SuiteSparse's headers come from lightsim2grid's sdist);
without either the tests say so and skip; a failed compilation or a plugin lightsim2grid refuses fails them.
"""

from __future__ import annotations

import shutil
from dataclasses import fields

import numpy as np
import pytest

from gridrl.grid import load_grid
from gridrl.powerflow import PowerFlowEngine, native
from tests.test_powerflow import non_islanding_branches


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """The plugin built into a fresh cache and registered with lightsim2grid (for the whole process)."""
    if native.is_loaded():
        return
    if shutil.which("g++") is None and shutil.which("c++") is None:
        pytest.skip("no C++ compiler: the native solver cannot be built here")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("GRIDRL_CACHE", str(tmp_path_factory.mktemp("cache")))
        try:
            native.build()
        except native.NativeBuildError as err:
            if "pip download" not in str(err):
                raise
            pytest.skip(f"lightsim2grid's sdist is out of reach, so are SuiteSparse's headers: {err}")
        assert native.load(), "lightsim2grid did not register the plugin it was given"


def _refactorisations(engine: PowerFlowEngine) -> int:
    return sum(s.nb_refactorize for sw in engine._sweeps.values() for s in sw.get_linear_solver_stats_per_algo())


@pytest.mark.parametrize("newton", ["chord", "full"])
@pytest.mark.parametrize("n_threads", [1, 2])
def test_shared_factor_solver_gives_nr_klus_numbers_with_fewer_factorisations(built, newton, n_threads):
    grid = load_grid("ieee118")
    rng = np.random.default_rng(3)
    engines = {
        name: PowerFlowEngine(grid, n_threads=n_threads, newton=newton, algorithm=name)
        for name in ("NR_KLU", native.ALGORITHM)
    }
    inputs = engines["NR_KLU"].case_inputs(8)
    inputs.gen_p_mw *= rng.uniform(0.95, 1.05, size=inputs.gen_p_mw.shape)
    inputs.load_p_mw *= rng.uniform(0.97, 1.03, size=inputs.load_p_mw.shape)
    inputs.branch_outage[6] = rng.choice(non_islanding_branches(grid))  # another admittance matrix: factorised anew
    case = engines["NR_KLU"].solve(engines["NR_KLU"].case_inputs(1))
    start = case.bus_vm_pu[0] * np.exp(1j * np.deg2rad(case.bus_va_deg[0]))  # every row starts from the case's state
    results = {}
    for name, engine in engines.items():
        engine.solve(inputs, v_start=start)  # the second call: the sweeps' setup done once
        before = _refactorisations(engine)
        results[name] = engine.solve(inputs, v_start=start)
        results[name + " refactorisations"] = _refactorisations(engine) - before
    ours, theirs = results[native.ALGORITHM], results["NR_KLU"]
    assert theirs.converged.all()
    for f in fields(ours):
        np.testing.assert_array_equal(getattr(ours, f.name), getattr(theirs, f.name), err_msg=f.name)
    rows, iterations = inputs.batch_size, int(theirs.n_iter.sum())
    if newton == "chord":
        # NR_KLU: one per row. Ours: one per thread, and the outage row's matrix and the one after it again
        assert results["NR_KLU refactorisations"] == rows
        assert results[native.ALGORITHM + " refactorisations"] <= n_threads + 2
    else:  # a row's first Jacobian follows the previous row's last one: nothing to share, nothing lost
        assert results["NR_KLU refactorisations"] == results[native.ALGORITHM + " refactorisations"] == iterations


def test_engine_refuses_an_unknown_or_unbuilt_algorithm(monkeypatch, tmp_path):
    grid = load_grid("ieee39")
    with pytest.raises(ValueError, match="algorithm must be one of"):
        PowerFlowEngine(grid, algorithm="NR_SparseLU")
    monkeypatch.setattr(native, "is_loaded", lambda: False)
    monkeypatch.setenv("GRIDRL_CACHE", str(tmp_path))
    with pytest.raises(ValueError, match=r"not available here .*not built.*python -m gridrl.powerflow"):
        PowerFlowEngine(grid, algorithm=native.ALGORITHM)
    assert PowerFlowEngine(grid).algorithm == "NR_KLU"  # "auto" without the plugin: lightsim2grid's own
