"""`make fixtures`: regenerate the small captures under fixtures/candumps/ (seeded, reproducible)."""

from __future__ import annotations

import sys
from pathlib import Path

START_EPOCH = 1_760_000_000.0  # 2025-10-09, an arbitrary fixed epoch so captures carry real timestamps


def make_sample(out: Path, cycle: str = "wvu_suburban", duration_s: float = 300.0, seed: int = 1) -> Path:
    from .capture.candump import write_candump_log
    from .samples import kinematic_trace
    from .vehicle.synth import frames_from_trace

    tr = kinematic_trace(cycle, duration_s=duration_s)
    fr = frames_from_trace(tr, seed=seed, t0=START_EPOCH, drop_rate=0.0005,
                           noise={"engine_speed_rpm": 1.0, "motor_torque_nm": 2.0})
    p = out / f"sample_{cycle}_{int(duration_s)}s.log.gz"
    write_candump_log(fr, p)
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
    p = out / "bad_lines.log"
    p.write_text(BAD_LINES)
    return p


def main(argv=None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    out = Path(argv[0] if argv else "fixtures/candumps")
    out.mkdir(parents=True, exist_ok=True)
    for p in (make_sample(out), make_bad(out)):
        print(f"wrote {p} ({p.stat().st_size} bytes)")


if __name__ == "__main__":
    main()
