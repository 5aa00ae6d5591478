"""The cognitive fields of TD-FALCON and the service that hosts them.

`CognitiveField` and `SnapshotError` load on first use, so that a process that only talks to a store (an agent
node) does not import the compiled kernels and numba."""

from typing import TYPE_CHECKING, Any

from policy_store.params import FieldParams

if TYPE_CHECKING:
    from policy_store.field import CognitiveField, SnapshotError

__all__ = ["CognitiveField", "FieldParams", "SnapshotError"]


def __getattr__(name: str) -> Any:
    if name in ("CognitiveField", "SnapshotError"):
        from policy_store import field

        return getattr(field, name)
    raise AttributeError(f"module 'policy_store' has no attribute {name!r}")
