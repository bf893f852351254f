"""tcdiag: CAN captures of post-transmission hybrid school buses turned into converter diagnoses.

The notebook API (the CLI is a thin shell over the same functions)::

    import tcdiag
    frames = tcdiag.read("bus.log")                 # Frames: every frame of a capture, any format
    dec = tcdiag.decode("bus.log")                  # Decoded: canonical signals; dec.wide(rate_hz=10)
    a = tcdiag.analyze("bus.log")                   # Analysis: a.states (DataFrame), a.ledger (dict)
    r = tcdiag.simulate("wvu_suburban", effects=["engine_braking"])   # SimResult: r.trace, r.ledger
    g = tcdiag.diagnose(["trip1.log", "trip2.log"])  # GapResult: g.summary (gap.json), g.residuals
    d = a.energy - r.energy                          # EnergyLedger: analysis minus simulation, entry by entry

Imports are lazy: ``import tcdiag`` costs nothing until one of these is called.
"""

__version__ = "0.1.0"

__all__ = ["read", "decode", "analyze", "simulate", "diagnose", "__version__"]


def read(path, fmt=None, strict: bool = False):
    """Every frame of a capture (candump, ASC, BLF, TRC, CSV, MF4; compressed too) as :class:`Frames`."""
    from .capture import read_capture

    return read_capture(path, fmt=fmt, strict=strict)


def decode(path, dbc=None, fmt=None, strict: bool = False, source_filter=None):
    """Decode a capture with DBCs (default: the bundled J1939 and hybrid ones) into canonical signals.

    Returns the :class:`tcdiag.decode.Decoded` signal store; ``.wide(rate_hz=10)`` gives a fixed-rate table."""
    from .decode import decode_capture

    return decode_capture(path, dbc, fmt=fmt, strict=strict, source_filter=source_filter)[1]


def analyze(path, dbc=None, vehicle=None, drive_model="physics", overrun_model="physics", rate_hz: float = 20.0, **kw):
    """Every sample's converter state and loss, engine braking and the trip ledger of a capture.

    Returns an :class:`tcdiag.analysis.analyze.Analysis` (``.states``, ``.ledger``, ``.notes``)."""
    from .analysis.analyze import analyze_capture

    return analyze_capture(path, dbc, vehicle=vehicle, rate_hz=rate_hz, drive_model=drive_model, overrun_model=overrun_model, **kw)[0]


def simulate(cycle, vehicle=None, effects=(), formulation="physical", **kw):
    """The bus on a drive cycle (bundled name, CSV or DataFrame); a :class:`SimResult` (trace, ledger)."""
    from .vehicle.model import simulate as _sim

    return _sim(cycle, vehicle, effects=effects, formulation=formulation, **kw)


def diagnose(trips, vehicle=None, effects="all", holdout="auto", **kw):
    """The sim-to-real gap diagnosis of one bus's trips (see docs/gap.md); a :class:`GapResult`."""
    from .gap.diagnose import diagnose as _diag

    return _diag(trips, vehicle=vehicle, effects=effects, holdout=holdout, **kw)
