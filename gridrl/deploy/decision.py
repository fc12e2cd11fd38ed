"""What the validated ensemble decides: each agent's proposal with its validation outcome (``Candidate``)
and the action executed with its reason (``Decision``)."""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np


@dataclass(frozen=True)
class Candidate(Mapping):
    """One agent's proposal and what validating it found.

    agent: the agent's index in the ensemble.
    refused: its action was not finite: never validated nor executed, ``reason`` says why; then
        ``validated``, ``feasible`` and ``converged`` are False and the power-flow fields None.
    validated: its AC power flow was solved; then ``converged``, ``feasible`` (``ControlProblem.solved``),
        ``freq_dev_hz``, ``overflow_count`` and ``loss_mw`` are the validated state's. A finite proposal not
        validated (``validation="ranked"`` validated a better-ranked feasible one first) has them None.
    loss_estimate_mw: the ranking's estimate of ``validation="ranked"`` (the objective's: the DC loss change
        in MW, or the production cost per h under ``objective="production_cost_per_h"``, plus ``SHED_RANK_WEIGHT``
        x the MW the proposal sheds on a grid with controllable loads); None with ``validation="all"`` and for a
        refused proposal.

    It also reads as a read-only mapping keyed by field name (``candidate["feasible"]``,
    ``candidate.get("validated")``, ``dict(candidate)``).
    """

    agent: int
    refused: bool
    reason: str = ""
    validated: bool = False
    feasible: bool | None = None
    converged: bool | None = None
    freq_dev_hz: float | None = None
    overflow_count: int | None = None
    loss_mw: float | None = None
    loss_estimate_mw: float | None = None

    @classmethod
    def refusal(cls, agent: int, reason: str) -> Candidate:
        """Agent ``agent``'s proposal refused unvalidated, ``reason`` naming its non-finite rows."""
        return cls(agent=agent, refused=True, reason=reason, validated=False, feasible=False, converged=False)

    def failure(self) -> str:
        """Why this proposal was not executed, as a fallback's reason lists it: the refusal, a diverged power
        flow, or the overflows and frequency deviation of its validated state."""
        if self.refused:
            return self.reason
        if not self.converged:
            return f"agent {self.agent}: diverged"
        return f"agent {self.agent}: {self.overflow_count} overflow(s), delta f {self.freq_dev_hz:+.3f} Hz"

    def __getitem__(self, key: str) -> Any:
        if key not in self._names():
            raise KeyError(key)
        return getattr(self, key)

    def __iter__(self) -> Iterator[str]:
        return iter(self._names())

    def __len__(self) -> int:
        return len(self._names())

    @classmethod
    def _names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))


@dataclass
class Decision:
    """What to execute and why.

    source: ``"agent <i>"`` (index into the ensemble), ``"oracle"``, ``"optimum"`` or ``"benchmark"``.
    action: (n_actions,) the chosen agent's action in [-1, 1], None for a fallback.
    gen_setpoint_mw: (n_gen,) setpoints to dispatch; shed_mw: (n_load,) load to shed.
    feasible: the validated state converged, has no overflow, |delta f| within tolerance and every unit's
        setpoint within [Pmin, Pmax] (``ControlProblem.solved``).
    freq_dev_hz, overflow_count, loss_mw: the validated state's frequency deviation, overflowing monitored
        elements and system losses.
    reason: why a fallback was used, and which agents' proposals were refused unvalidated ("agent 2
        proposed a non-finite action (NaN at action rows [3])"); '' when an agent's action passed
        validation and none was refused.
    candidates: one ``Candidate`` per agent, in ensemble order.
    timings_ms: observation, policies, validation, fallback, total.
    """

    source: str
    action: np.ndarray | None
    gen_setpoint_mw: np.ndarray
    shed_mw: np.ndarray
    feasible: bool
    freq_dev_hz: float
    overflow_count: int
    loss_mw: float
    reason: str = ""
    candidates: list[Candidate] = field(default_factory=list)
    timings_ms: dict[str, float] = field(default_factory=dict)
