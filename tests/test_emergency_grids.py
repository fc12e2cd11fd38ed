"""The bundled emergency families hold their premise: on their snapshots re-dispatch alone is sometimes not enough
(the AC optimum without the controllable loads is infeasible), the optimum with them solves every snapshot, and it
sheds only where re-dispatch alone cannot solve."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from gridrl.grid import load_grid
from gridrl.scenarios.optimum import ACOptimum
from gridrl.scenarios.problem import ControlProblem
from gridrl.scenarios.sampler import SnapshotSampler

#: MW of minimum shedding below which a snapshot counts as needing none (the reports' SHED_RESOLUTION_MW)
SHED_RESOLUTION_MW = 0.1


@pytest.mark.parametrize("name", ["ieee39_emergency", "ieee118_emergency"])
def test_emergency_family_needs_shedding_only_where_redispatch_fails(name):
    grid = load_grid(name)
    assert len(grid.controllable_loads) > 0
    problem = ControlProblem(grid)
    no_shedding = ControlProblem(dataclasses.replace(grid, controllable_loads=np.zeros(0, dtype=np.int64)))
    with_shed, without = ACOptimum(problem), ACOptimum(no_shedding)
    batch = SnapshotSampler(problem).sample(12, np.random.default_rng(3))
    inputs, post = batch.post_inputs(), batch.post
    needed = 0
    for i in range(batch.post.batch_size):
        row = (inputs.rows(slice(i, i + 1)), post.rows(slice(i, i + 1)))
        best, plain = with_shed.solve(*row), without.solve(*row)
        assert best.feasible, f"{name}: snapshot {i} unsolved even with shedding"
        if plain.feasible:
            assert best.shed_mw.sum() < SHED_RESOLUTION_MW, f"{name}: snapshot {i} shed without need"
        else:
            assert best.shed_mw.sum() >= SHED_RESOLUTION_MW
            needed += 1
    assert 0 < needed < batch.post.batch_size, f"{name}: shedding needed on {needed} of 12 snapshots"
