"""Torque converter models: physics from geometry (3 regimes), curve fits, ADVISOR lookup."""

from .geometry import DEFAULT_GEOMETRY, FlowPath, Geometry, default_geometry, load_geometry, preset_names
from .models import MODE_NAMES, MODEL_NAMES, get_model, solve
from .states import STATE_NAMES, ConverterState, classify
from .physics import LOCKED, NO_FLOW, REGIME_NAMES, ConverterPhysics, OperatingPoints, physics_for

__all__ = [
    "DEFAULT_GEOMETRY", "FlowPath", "Geometry", "default_geometry", "load_geometry", "preset_names",
    "MODE_NAMES", "MODEL_NAMES", "get_model", "solve",
    "LOCKED", "NO_FLOW", "REGIME_NAMES", "ConverterPhysics", "OperatingPoints", "physics_for",
    "STATE_NAMES", "ConverterState", "classify",
]
