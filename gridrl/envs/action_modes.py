"""How an agent's action becomes setpoints (eq. 18 and its variant), and the check that a policy acts in the
mode it was trained in.

A policy's file records its training env's ``action_mode`` in its meta; the same action means a different
re-dispatch in the other mode (a benchmark-residual policy stepped with eq. 18 alone leaves the lost power
uncovered), so where the library sees both the policy's mode and the env's, a mismatch is refused.
"""

from __future__ import annotations

from gridrl.errors import InputError

ACTION_MODES = ("reserve_share", "benchmark_residual")
DEFAULT_ACTION_MODE = "benchmark_residual"  # training's default (conf/env/default.yaml) and every env's
LEGACY_ACTION_MODE = "reserve_share"  # what a policy whose meta has no action_mode was trained with


class ActionModeMismatchError(InputError):
    """A policy stepped in an env whose action mode is not the one it was trained in."""


def action_mode_of(policy_or_meta) -> str | None:
    """The action mode a policy (anything with a ``meta`` dict, or the meta dict itself) was trained in; None
    for a bare network that carries no meta."""
    meta = policy_or_meta if isinstance(policy_or_meta, dict) else getattr(policy_or_meta, "meta", None)
    if not isinstance(meta, dict):
        return None
    return str(meta.get("action_mode", LEGACY_ACTION_MODE))


def check_action_mode(policy_or_meta, action_mode: str, where: str = "the env") -> None:
    """Refuse (``ActionModeMismatchError``, one line naming both modes) a policy trained in another action mode
    than ``action_mode``; a policy without meta passes (the library cannot see its mode)."""
    trained = action_mode_of(policy_or_meta)
    if trained is None or trained == action_mode:
        return
    meta = policy_or_meta if isinstance(policy_or_meta, dict) else policy_or_meta.meta
    name = meta.get("path") or f"{meta.get('algo', 'policy')} seed {meta.get('seed', '?')}"
    raise ActionModeMismatchError(
        f"{name}: trained with action_mode={trained!r}, but {where} has action_mode={action_mode!r}; "
        f"make the env with action_mode={trained!r} (gridrl.deploy.make_env_for does)"
    )
