"""The time-field network: Fourier features, PirateNet trunk, metrics, point-cloud attention."""
from .timefield import FieldCostToGo, ModelConfig, TimeField

__all__ = ["FieldCostToGo", "ModelConfig", "TimeField"]
