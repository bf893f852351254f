"""Plant B: a second, independent forward-facing simulator of the IC Bus plug-in hybrid school bus.

Driver-in-the-loop, dynamic engine/converter/transmission, pack and standby loads, CAN captures
with realistic sensor and bus artefacts. See docs/plantb.md.
"""

from .cycles import Cycle, cycle_names, load_cycle, random_route
from .params import EFFECTS, Unit, ambient_at_hour, draw_effect_params, draw_unit, nominal_unit
from .sim import TripResult, simulate_trip
from .can import write_trip

__all__ = ["EFFECTS", "Unit", "Cycle", "TripResult", "ambient_at_hour", "cycle_names", "draw_effect_params",
           "draw_unit", "load_cycle", "nominal_unit", "random_route", "simulate_trip", "write_trip"]
