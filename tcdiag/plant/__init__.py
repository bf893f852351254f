"""An independent plant of the hybrid school bus: a forward, driver-in-the-loop simulation written
from physics and public sources (not from tcdiag.vehicle), and the CAN captures a real bus writes.

    from tcdiag.plant import EFFECTS, draw_unit, random_route, load_cycle, simulate_trip, write_trip

See docs/plant.md.
"""

from .effects import EFFECTS, ambient_at_hour, draw_effect_params, resolve_effects
from .routes import Cycle, cycle_names, load_cycle, random_route
from .sim import TripResult, energy_balance, simulate_trip
from .unit import Unit, draw_unit, nominal_unit

__all__ = ["EFFECTS", "ambient_at_hour", "Cycle", "TripResult", "Unit", "cycle_names", "draw_effect_params", "draw_unit", "energy_balance",
           "load_cycle", "nominal_unit", "random_route", "resolve_effects", "simulate_trip", "write_trip"]


def write_trip(*args, **kwargs):
    """Write a simulated trip as a candump -l log plus NAME.truth.json (see tcdiag.plant.can)."""
    from .can import write_trip as _w

    return _w(*args, **kwargs)
