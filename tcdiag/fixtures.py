"""`make fixtures`: regenerate the captures under fixtures/candumps/ (seeded, reproducible).

Each simulated capture is a full drive cycle run through the vehicle model and written through the
project's DBCs by `tcdiag synth` logic, with its ground-truth JSON beside it. Timestamps are exactly
periodic (jitter 0) to keep the committed files small; `tcdiag synth` defaults to 0.3 ms jitter.
"""

from __future__ import annotations

import sys
from pathlib import Path

EFFECTS = ("converter_overrun", "engine_braking")
SIMULATED = (
    ("wvu_suburban", "baseline", (), 1),
    ("wvu_suburban", "overrun_braking", EFFECTS, 2),
    ("udds_hdv", "baseline", (), 3),
    ("udds_hdv", "overrun_braking", EFFECTS, 4),
)


# one bus per configuration: the two cycles of a configuration are two trips of that bus (gap diagnose)
BUS_OF_LABEL = {"baseline": "bus-100", "overrun_braking": "bus-101"}


def make_simulated(out: Path, cycle: str, label: str, effects, seed: int) -> Path:
    """Write one simulated fixture capture (and its truth JSON) into ``out``."""
    from .synth.capture import synth_capture

    p = out / f"{cycle}_{label}.log.xz"
    synth_capture(cycle, p, effects=effects, seed=seed, jitter_ms=0.0, drop_rate=0.0005,
                  bus=BUS_OF_LABEL[label], district="fixture-district", date="2025-10-09")
    return p


BAD_LINES = """\
(1760000000.000000) can0 0CF00400#FF7D7DC0120000FF
(1760000000.010000) can0 0CF00400#FF7D7DC012000
(1760000000.020000) can0 0CF00400#FF7D7DC0120000FF
this is not a candump line
(1760000000.030000) can0 0CF00400#FF7D7DZZ120000FF
(1760000000.040000) can0 0CF00400#FF7D7DC0120000FF
(1760000000.035000) can0 0CF00400#FF7D7DC0120000FF
(17600x0000.050000) can0 0CF00400#FF7D7DC0120000FF
(1760000000.060000) can0 0CF0040#FF7D7DC0120000FF
(1760000000.070000) can0 120#0011223344556677
(1760000000.080000) can0 120#001122334455667788
(1760000000.090000) can0 123#R
(1760000000.100000) can0 20000080#0000000000000000
(1760000000.110000) can1 120##1001122334455667788990011
(1760000000.120000) can0 0CF00400#FF7D7DC0120000FF T

(1760000000.130000) can0 0CF00400#FF7D7DC0120000FF extra
(1760000000.140000) can0 0CF00400#FF7D7DC0120000FF
(1760000000.150000) can0 0CF00400#FF7D"""


def make_bad(out: Path) -> Path:
    """Write the bad-lines fixture into ``out``."""
    p = out / "bad_lines.log"
    p.write_text(BAD_LINES)
    return p


def main(argv=None) -> None:
    """`make fixtures`: regenerate every fixture into the folder given (default fixtures/candumps)."""
    argv = sys.argv[1:] if argv is None else argv
    out = Path(argv[0] if argv else "fixtures/candumps")
    out.mkdir(parents=True, exist_ok=True)
    for cycle, label, effects, seed in SIMULATED:
        p = make_simulated(out, cycle, label, effects, seed)
        print(f"wrote {p} ({p.stat().st_size} bytes)")
    p = make_bad(out)
    print(f"wrote {p} ({p.stat().st_size} bytes)")


if __name__ == "__main__":
    main()
