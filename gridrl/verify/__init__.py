"""Layer 8 (beside report): decisions replayed in the time domain (ANDES), and the campaign that compares
them with the steady-state check.

``replay(snapshot, decision) -> Replay``: the HVDC block, the decision's setpoints after a delay, the
centre-of-inertia and bus frequencies, every monitored flow's trace, nadir, RoCoF, settled values, and
whether the simulation failed and why. ANDES (extra ``verify``) is imported only when a replay is built.
"""

from gridrl.verify.dynamics import Dynamics, DynamicsConfigError, load_dynamics
from gridrl.verify.replay import (
    PreparedSnapshot,
    Replay,
    TimeDomainSimulator,
    VerifyError,
    andes_cache_dir,
    prepare_andes,
    replay,
)

__all__ = [
    "Dynamics",
    "DynamicsConfigError",
    "PreparedSnapshot",
    "Replay",
    "TimeDomainSimulator",
    "VerifyError",
    "andes_cache_dir",
    "load_dynamics",
    "prepare_andes",
    "replay",
]
