"""`tcdiag live` and `tcdiag replay`: a live bus decoded and recorded; a capture played onto a bus."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import List, Optional

import typer
from rich.table import Table

from ..defaults import DEFAULT_GEOMETRY, DEFAULT_VEHICLE
from ..errors import TcdiagError
from ._shared import RATE_HZ, _fail, _num, app, console, out


def _dashboard(lc):
    from rich.panel import Panel

    st = lc.stats
    el = max(time.time() - st.started, 1e-9)
    t = Table.grid(padding=(0, 2))
    t.add_column(justify="right")
    t.add_column()
    lt = lc.latest
    t.add_row("state", f"[bold]{lt.get('state', '-')}[/]")
    t.add_row("speed ratio", f"{lt.get('speed_ratio', float('nan')):.3f}")
    t.add_row("converter loss", f"{lt.get('loss_kw', float('nan')):.2f} kW")
    t.add_row("engine / turbine", f"{lt.get('engine_rpm', float('nan')):.0f} / {lt.get('turbine_rpm', float('nan')):.0f} rpm")
    t.add_row("frames", f"{st.received:,} ({st.received / el:,.0f}/s), recorded {st.recorded:,}")
    t.add_row("error frames / bus errors", f"{st.error_frames} / {st.bus_errors} (reconnects {st.reconnects})")
    t.add_row("kernel drops", str(st.kernel_drops))
    ref = lc.reference_torque_nm
    t.add_row("reference torque", f"{ref:.0f} N·m (EC1)" if ref else "vehicle preset (no EC1 yet)")
    if lc.transport_messages:
        t.add_row("J1939 transport", ", ".join(f"{k} {v}" for k, v in sorted(lc.transport_messages.items())))
    dtcs = lc.active_dtcs
    if dtcs:
        t.add_row("[yellow]active DTCs (DM1)[/]", "; ".join(
            f"SA 0x{d['source']:02X} SPN {d['spn']} FMI {d['fmi']}" + (f" ×{d['occurrences']}" if d["occurrences"] else "")
            for d in dtcs[:6]) + (" ..." if len(dtcs) > 6 else ""))
    for k, v in lc.cumulative_wh.items():
        if v:
            t.add_row(f"loss in {k}", f"{v:,.1f} Wh")
    t.add_row("engine braking", f"{lc.engine_braking_wh:,.1f} Wh")
    return Panel(t, title="tcdiag live", subtitle=st.last_error or "Ctrl-C to stop")


@app.command()
def live(
    interface: str = typer.Option("socketcan", "--interface", "-i", help="python-can interface: socketcan, virtual, udp_multicast, ..."),
    channel: str = typer.Option("vcan0", "--channel", "-c", help="bus channel"),
    dbc: List[Path] = typer.Option([], "--dbc", help="DBC file; repeat (default: the bundled DBCs)"),
    record: Optional[Path] = typer.Option(None, "--record", help="append every frame to this candump -l file"),
    out_dir: Optional[Path] = typer.Option(None, "--out", "-o", help="rolling Parquet segments of states and live.json"),
    duration: Optional[float] = typer.Option(None, "--duration", help="stop after this many seconds", callback=_num(above=0, what=" s")),
    model: str = typer.Option("physics", "--model", help="converter model for all regimes (as analyze)"),
    drive_model: Optional[str] = typer.Option(None, "--drive-model", help="override the model for regimes 1-2"),
    overrun_model: Optional[str] = typer.Option(None, "--overrun-model", help="override the model for regime 3"),
    vehicle: str = typer.Option(DEFAULT_VEHICLE, "--vehicle", help="vehicle preset or TOML (as analyze)"),
    geometry: str = typer.Option(DEFAULT_GEOMETRY, "--geometry", "-g", help="converter geometry preset or TOML (as analyze)"),
    rate: float = typer.Option(20.0, "--rate", help="analysis grid, Hz (as analyze)", callback=RATE_HZ),
    ready_file: Optional[Path] = typer.Option(None, "--ready-file", help="touch this file once the bus is open"),
    quiet: bool = typer.Option(False, "--quiet", help="no dashboard"),
):
    """Decode and classify a live bus; record it losslessly. Ctrl-C or SIGTERM flushes and exits.

    [bold]Examples[/]

      tcdiag live --interface socketcan --channel vcan0 --record bus.log --out live/

      tcdiag live -i virtual -c test --duration 10 --quiet
    """
    from ..live import LiveCapture

    if out_dir is not None:  # written as it comes (no staging), into a new folder or one of live's own
        from ..outdir import refuse_foreign

        try:
            refuse_foreign(out_dir, allow=("states-*.parquet", "live.json", ".*"))
        except TcdiagError as e:
            _fail(e)
    lc = LiveCapture({"interface": interface, "channel": channel}, dbcs=dbc or None, record=record, out_dir=out_dir,
                     drive_model=drive_model or model, overrun_model=overrun_model or model, vehicle=vehicle,
                     geometry=geometry, rate_hz=rate)
    try:
        lc.start()
        if ready_file is not None:
            ready_file.write_text("ready\n")
        if quiet:
            summary = lc.run(duration)
        else:
            from rich.live import Live

            with Live(_dashboard(lc), console=console, refresh_per_second=4) as view:
                summary = lc.run(duration, on_tick=lambda c: view.update(_dashboard(c)))
    except (TcdiagError, OSError) as e:
        _fail(e)
    out.print_json(json.dumps(summary, default=float))


@app.command()
def replay(
    capture: Path = typer.Argument(..., help="capture to play"),
    interface: str = typer.Option("socketcan", "--interface", "-i", help="python-can interface"),
    channel: str = typer.Option("vcan0", "--channel", "-c", help="bus channel"),
    rate: float = typer.Option(1.0, "--rate", help="1 = original timing, 2 = twice as fast, 0 = as fast as possible",
                              callback=_num(lo=0, hi=1e6)),
):
    """Play a capture onto a bus with its original timing (or faster), for benches and tests.

    [bold]Examples[/]

      tcdiag replay fixtures/candumps/udds_hdv_baseline.log.xz -i socketcan -c vcan0

      tcdiag replay bus.log -i virtual -c test --rate 10
    """
    from ..live import replay as do_replay

    try:
        n = do_replay(capture, bus_kwargs={"interface": interface, "channel": channel}, rate=rate)
    except (TcdiagError, OSError) as e:
        _fail(e)
    out.print(f"sent {n:,} frames")
