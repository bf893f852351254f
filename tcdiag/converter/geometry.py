"""Torque converter geometry: the 18 + 18 blade parameters of seed Table 3-2.

Angles are stored in radians, radii in m, areas in m². Files (TOML) carry angles in degrees.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources

from ..defaults import DEFAULT_GEOMETRY
from pathlib import Path

from ..errors import GeometryError
from ..units import rad_s_to_rpm, rpm_to_rad_s

LOCATIONS = ("ie", "ix", "te", "tx", "se", "sx")
"""Blade locations: impeller, turbine, stator; e = entrance, x = exit (in the direction of flow)."""


@dataclass(frozen=True)
class FlowPath:
    """Blade radius, angle and flow area at the six transitions for one flow direction.

    Attributes are named ``r_<loc>`` (m), ``alpha_<loc>`` (rad) and ``area_<loc>`` (m²),
    ``<loc>`` one of :data:`LOCATIONS`.
    """

    r_ie: float
    r_ix: float
    r_te: float
    r_tx: float
    r_se: float
    r_sx: float
    alpha_ie: float
    alpha_ix: float
    alpha_te: float
    alpha_tx: float
    alpha_se: float
    alpha_sx: float
    area_ie: float
    area_ix: float
    area_te: float
    area_tx: float
    area_se: float
    area_sx: float

    def r(self, loc: str) -> float:
        """Radius (m) at location ``loc``, as the geometry's fields name it (ie, ix, te, tx, se, sx, ...)."""
        return getattr(self, f"r_{loc}")

    def t(self, loc: str) -> float:
        """tan(alpha)/A at a location (1/m²): the relative tangential velocity per unit flow."""
        return math.tan(getattr(self, f"alpha_{loc}")) / getattr(self, f"area_{loc}")

    def validate(self, which: str) -> None:
        """Raise GeometryError where a radius, area or angle is missing or out of its physical range."""
        for loc in LOCATIONS:
            for kind in ("r", "area"):
                name = f"{kind}_{loc}"
                v = getattr(self, name)
                if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                    raise GeometryError(f"[{which}] {name} must be a positive number, got {v!r}")
            a = getattr(self, f"alpha_{loc}")
            if not (math.isfinite(a) and abs(a) < math.pi / 2 - 1e-6):
                raise GeometryError(
                    f"[{which}] alpha_{loc} must lie strictly between -90° and 90°, "
                    f"got {math.degrees(a):.3f}°"
                )

    def scaled(self, factors: dict[str, float]) -> "FlowPath":
        """The geometry scaled by a length factor (radii × f, areas × f²), angles kept."""
        return dataclasses.replace(self, **{k: getattr(self, k) * f for k, f in factors.items()})


@dataclass(frozen=True)
class Geometry:
    """A torque converter: positive-flow and negative-flow (primed) blade geometry and fluid.

    Parameters
    ----------
    positive : FlowPath
        Regimes 1 and 2 (flow impeller → turbine → stator), seed Table 3-2 unprimed.
    negative : FlowPath
        Regime 3 (overrun, flow impeller → stator → turbine), seed Table 3-2 primed.
    rho : float
        Fluid density, kg/m³ (Dexron 844.3).
    cf : float
        Friction coefficient of the secondary flow, seed Eq. 3.14.
    idle_speed : float
        Engine idle speed, rad/s (the floor of the known-turbine mode, Appendix 2).
    """

    positive: FlowPath
    negative: FlowPath
    rho: float = 844.3
    cf: float = 0.5
    idle_speed: float = rpm_to_rad_s(700.0)
    name: str = "custom"
    description: str = field(default="", compare=False)

    def __post_init__(self) -> None:
        self.positive.validate("positive")
        self.negative.validate("negative")
        for name in ("rho", "cf"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise GeometryError(f"{name} must be a positive number, got {v!r}")
        if not (math.isfinite(self.idle_speed) and self.idle_speed >= 0):
            raise GeometryError(f"idle_speed must be >= 0 rad/s, got {self.idle_speed!r}")

    # -- files -----------------------------------------------------------------------------
    @classmethod
    def from_dict(cls, d: dict, source: str = "<dict>") -> "Geometry":
        """A geometry from a parsed TOML dict (radii m, areas m², angles deg)."""
        def path(section: str) -> FlowPath:
            if section not in d:
                raise GeometryError(f"{source}: missing section [{section}]")
            sec = d[section]
            kw = {}
            for loc in LOCATIONS:
                for key, unit, conv in (
                    ("r", "m", 1.0),
                    ("area", "m2", 1.0),
                    ("alpha", "deg", math.pi / 180.0),
                ):
                    fname = f"{key}_{loc}_{unit}"
                    if fname not in sec:
                        raise GeometryError(f"{source}: [{section}] is missing {fname}")
                    v = sec[fname]
                    if isinstance(v, bool) or not isinstance(v, (int, float)):
                        raise GeometryError(f"{source}: [{section}] {fname} must be a number, got {v!r}")
                    kw[f"{key}_{loc}"] = float(v) * conv
            unknown = set(sec) - {f"{k}_{loc}_{u}" for loc in LOCATIONS for k, u in (("r", "m"), ("area", "m2"), ("alpha", "deg"))}
            if unknown:
                raise GeometryError(f"{source}: [{section}] has unknown keys {sorted(unknown)}")
            try:
                fp = FlowPath(**kw)
                fp.validate(section)
            except GeometryError as e:
                raise GeometryError(f"{source}: {e}") from None
            return fp

        try:
            return cls(
                positive=path("positive"),
                negative=path("negative"),
                rho=float(d.get("rho_kg_m3", 844.3)),
                cf=float(d.get("cf", 0.5)),
                idle_speed=rpm_to_rad_s(float(d.get("idle_speed_rpm", 700.0))),
                name=str(d.get("name", "custom")),
                description=str(d.get("description", "")),
            )
        except GeometryError as e:
            if str(e).startswith(source):
                raise
            raise GeometryError(f"{source}: {e}") from None

    @classmethod
    def load(cls, path: str | Path) -> "Geometry":
        """A converter geometry by preset name (e.g. ``allison_tc210``) or TOML path (radii m, areas
        m², angles deg)."""
        p = Path(path)
        try:
            d = tomllib.loads(p.read_text())
        except FileNotFoundError:
            raise GeometryError(f"geometry file not found: {p}") from None
        except tomllib.TOMLDecodeError as e:
            raise GeometryError(f"{p}: not valid TOML: {e}") from None
        return cls.from_dict(d, source=str(p))

    def to_toml(self) -> str:
        """The geometry as TOML text (loadable by :func:`load`)."""
        lines = [
            f'name = "{self.name}"',
            f'description = "{self.description}"',
            f"rho_kg_m3 = {self.rho!r}",
            f"cf = {self.cf!r}",
            f"idle_speed_rpm = {rad_s_to_rpm(self.idle_speed)!r}",
        ]
        for section, fp in (("positive", self.positive), ("negative", self.negative)):
            lines += ["", f"[{section}]"]
            for loc in LOCATIONS:
                lines.append(f"alpha_{loc}_deg = {math.degrees(getattr(fp, 'alpha_' + loc))!r}")
            for loc in LOCATIONS:
                lines.append(f"r_{loc}_m = {getattr(fp, 'r_' + loc)!r}")
            for loc in LOCATIONS:
                lines.append(f"area_{loc}_m2 = {getattr(fp, 'area_' + loc)!r}")
        return "\n".join(lines) + "\n"

    def save(self, path: str | Path) -> None:
        """Write the geometry as a TOML file."""
        Path(path).write_text(self.to_toml())


@functools.lru_cache(maxsize=1)
def _preset_names() -> tuple:
    return tuple(preset_names())


def preset_names() -> list[str]:
    """Names of the bundled geometry presets."""
    root = resources.files("tcdiag.data").joinpath("geometry")
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".toml"))


@functools.lru_cache(maxsize=None)
def _preset(name: str) -> Geometry:
    text = resources.files("tcdiag.data").joinpath("geometry", name + ".toml").read_text()
    return Geometry.from_dict(tomllib.loads(text), source=f"preset {name}")


def load_geometry(name_or_path: str | Path | None = None) -> Geometry:
    """A preset by name (default ``allison_tc210``) or a TOML file by path."""
    if name_or_path is None:
        name_or_path = DEFAULT_GEOMETRY
    if isinstance(name_or_path, Geometry):
        return name_or_path
    s = str(name_or_path)
    if s in _preset_names():
        return _preset(s)
    p = Path(s)
    if p.exists():
        return Geometry.load(p)
    raise GeometryError(f"unknown geometry {s!r}: not a preset ({', '.join(preset_names())}) nor a file")


def default_geometry() -> Geometry:
    """The default converter geometry (:data:`DEFAULT_GEOMETRY`)."""
    return load_geometry(DEFAULT_GEOMETRY)
