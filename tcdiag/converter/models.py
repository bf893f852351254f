"""One interface over the four converter models and the four application modes.

>>> from tcdiag.converter import get_model
>>> m = get_model("physics")
>>> op = m.known_speeds([100.0], [130.0])      # overrun: regime 3
>>> int(op.regime[0]), round(float(op.tau_t[0]), 1)
(3, -101.2)

Models: ``physics`` (exact, from geometry), ``curvefit`` (the seed's fast procedures with coefficients
regenerated from the physics of the geometry), ``seed-curvefit`` (the same procedures with the seed's
published coefficients), ``advisor-lookup`` (ADVISOR's tables).

Modes (seed Table 3-1): ``known-turbine`` (τ_t, ω_t), ``known-impeller`` (τ_i, ω_i), ``known-speeds``
(ω_i, ω_t), ``known-torques`` (τ_i, τ_t: indeterminate, raises :class:`IndeterminateModeError`).
"""

from __future__ import annotations

import functools

import numpy as np

from ..errors import IndeterminateModeError, option
from ..units import rad_s_to_rpm
from . import curvefit as CF
from . import inverse
from .geometry import DEFAULT_GEOMETRY, Geometry, load_geometry
from .lookup import AdvisorLookup
from .physics import OperatingPoints, physics_for

MODEL_NAMES = ("physics", "curvefit", "seed-curvefit", "advisor-lookup")
MODE_NAMES = ("known-turbine", "known-impeller", "known-speeds", "known-torques")

_KNOWN_TORQUES_MSG = (
    "known torques (τ_i, τ_t) do not determine the converter's speeds: in regimes 2 and 3 the torque "
    "ratio is identically 1 for every speed ratio (seed 3.3, Table 3-1, mode 4), so any SR above the "
    "coupling point fits. Give one speed as well (known-turbine: {tt} {wt}, known-impeller: {ti} {wi}, "
    "or known-speeds: {wi} {wt})."
).format(tt=option("tau_t"), wt=option("omega_t"), ti=option("tau_i"), wi=option("omega_i")
)


class _Base:
    name = "base"

    def known_torques(self, tau_i=None, tau_t=None):
        raise IndeterminateModeError(_KNOWN_TORQUES_MSG)


class PhysicsModel(_Base):
    """The converter from its geometry (seed ch. 3): every mode solved from the flow balance; speeds
    rad/s, torques N·m."""
    name = "physics"

    def __init__(self, geom: Geometry):
        self.geom = geom
        self.cv = physics_for(geom)
        self.coupling_point = self.cv.coupling_point

    def known_speeds(self, omega_i, omega_t, locked=None) -> OperatingPoints:
        """Torques (N·m), flow and loss from impeller and turbine speeds (rad/s)."""
        return self.cv.known_speeds(omega_i, omega_t, locked=locked)

    def known_turbine(self, tau_t, omega_t, idle_floor=True, locked=None) -> OperatingPoints:
        """Impeller speed and torque from turbine torque (N·m) and speed (rad/s); ``idle_floor`` keeps
        ω_i ≥ idle."""
        floor = self.geom.idle_speed if idle_floor else None
        op, _ = inverse.known_turbine(self.cv, tau_t, omega_t, idle_floor=floor, locked=locked)
        return op

    def known_impeller(self, tau_i, omega_i, locked=None) -> OperatingPoints:
        """Turbine speed and torque from impeller torque (N·m) and speed (rad/s)."""
        op, _ = inverse.known_impeller(self.cv, tau_i, omega_i, locked=locked)
        return op


class CurveFitModel(_Base):
    """The converter from curve fits of the physics (regenerated or the seed's coefficients): fast,
    approximate."""
    def __init__(self, geom: Geometry, fits: CF.CurveFitSet, name: str):
        self.geom = geom
        self.fits = fits
        self.name = name
        self.coupling_point = fits.coupling_point

    def known_speeds(self, omega_i, omega_t, locked=None) -> OperatingPoints:
        """Torques (N·m) and loss from impeller and turbine speeds (rad/s), by the curve fits."""
        return CF.fast_known_speeds(self.fits, self.geom, omega_i, omega_t, locked=locked)

    def known_turbine(self, tau_t, omega_t, idle_floor=True, locked=None) -> OperatingPoints:
        """Impeller speed and torque from turbine torque (N·m) and speed (rad/s), by the curve fits."""
        op = CF.fast_known_turbine(self.fits, self.geom, tau_t, omega_t, idle_floor=idle_floor)
        return _apply_lock(op, locked, "turbine")

    def known_impeller(self, tau_i, omega_i, locked=None) -> OperatingPoints:
        """Turbine speed and torque from impeller torque (N·m) and speed (rad/s), by the curve fits."""
        op = CF.fast_known_impeller(self.fits, self.geom, tau_i, omega_i)
        return _apply_lock(op, locked, "impeller")


class LookupModel(AdvisorLookup, _Base):
    """ADVISOR's lookup-table converter (TX_AUTO4), weak in overrun by construction (its table ends at
    SR 1.11)."""
    pass


def _apply_lock(op: OperatingPoints, locked, known: str) -> OperatingPoints:
    if locked is None:
        return op
    lk = np.broadcast_to(np.asarray(locked, bool), op.regime.shape)
    if not lk.any():
        return op
    if known == "turbine":
        wi = np.where(lk, op.omega_t, op.omega_i)
        ti = np.where(lk, op.tau_t, op.tau_i)
        wt, tt = op.omega_t, op.tau_t
    else:
        wt = np.where(lk, op.omega_i, op.omega_t)
        tt = np.where(lk, op.tau_i, op.tau_t)
        wi, ti = op.omega_i, op.tau_i
    reg = np.where(lk, 4, op.regime).astype(np.int8)
    return OperatingPoints(reg, wi, wt, op.omega_s, np.where(lk, 0.0, op.Q), ti, tt, tt - ti)


@functools.lru_cache(maxsize=32)
def _model(name: str, geom: Geometry):
    if name == "physics":
        return PhysicsModel(geom)
    if name == "curvefit":
        return CurveFitModel(geom, CF.generate(geom), "curvefit")
    if name == "seed-curvefit":
        return CurveFitModel(geom, CF.SEED, "seed-curvefit")
    if name == "advisor-lookup":
        return LookupModel(idle_speed=geom.idle_speed)
    raise ValueError(f"unknown converter model {name!r}; choose one of {', '.join(MODEL_NAMES)}")


def get_model(name: str = "physics", geometry: Geometry | str | None = None):
    """A converter model by name; ``geometry`` is a :class:`Geometry`, a preset name or a TOML path."""
    geom = geometry if isinstance(geometry, Geometry) else load_geometry(geometry)
    return _model(name, geom)


def solve(mode: str, model: str = "physics", geometry=None, *, omega_i=None, omega_t=None,
          tau_i=None, tau_t=None, idle_floor: bool = True, locked=None) -> OperatingPoints:
    """Solve the converter in one of the four application modes (seed Table 3-1)."""
    m = get_model(model, geometry)
    given = {k for k, v in dict(omega_i=omega_i, omega_t=omega_t, tau_i=tau_i, tau_t=tau_t).items() if v is not None}
    need = {
        "known-turbine": {"tau_t", "omega_t"},
        "known-impeller": {"tau_i", "omega_i"},
        "known-speeds": {"omega_i", "omega_t"},
        "known-torques": {"tau_i", "tau_t"},
    }
    if mode not in need:
        raise ValueError(f"unknown mode {mode!r}; choose one of {', '.join(MODE_NAMES)}")
    if mode == "known-torques":
        return m.known_torques(tau_i, tau_t)
    missing = need[mode] - given
    if missing:
        raise ValueError(f"mode {mode} needs {', '.join(sorted(need[mode]))}; missing {', '.join(sorted(missing))}")
    extra = given - need[mode]
    if extra:
        raise ValueError(f"mode {mode} takes {', '.join(sorted(need[mode]))}; {', '.join(sorted(extra))} would over-determine it")
    if mode == "known-speeds":
        return m.known_speeds(omega_i, omega_t, locked=locked)
    if mode == "known-turbine":
        return m.known_turbine(tau_t, omega_t, idle_floor=idle_floor, locked=locked)
    return m.known_impeller(tau_i, omega_i, locked=locked)


def model_curves(model_name: str, geometry: str = DEFAULT_GEOMETRY) -> dict:
    """TR and K-factor (rpm/√N·m) against SR 0–2.5 of one converter model on one geometry."""
    m = get_model(model_name, geometry)
    sr = np.linspace(0, 2.5, 500)
    op = m.known_speeds(np.full(sr.size, 150.0), 150.0 * sr)
    return {"sr": sr, "tr": op.tr, "k_rpm": rad_s_to_rpm(op.k_factor)}
