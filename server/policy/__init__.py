"""Policies behind one interface: the default flow-matching chunk policy and its training."""

from server.policy.base import (
    CheckpointError,
    Policy,
    PolicyError,
    PolicyInputError,
)

__all__ = ["CheckpointError", "Policy", "PolicyError", "PolicyInputError", "load_policy"]


def load_policy(path, device="cpu"):
    """Load a saved policy (imports torch-heavy modules only when called)."""
    from server.policy.checkpoint import load_policy as _load

    return _load(path, device=device)
