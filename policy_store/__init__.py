"""The cognitive fields of TD-FALCON and the service that hosts them."""

from policy_store.field import CognitiveField, SnapshotError
from policy_store.params import FieldParams

__all__ = ["CognitiveField", "FieldParams", "SnapshotError"]
