"""`make demo`: the main job on the bundled sample capture.

Analyzes the simulated WVU suburban capture (converter overrun and engine braking on): every sample's
converter state and loss, the trip ledger, the seed's figures and report.html; also writes the
decoded signal store and the converter's characteristic curves.
"""

from __future__ import annotations

import json
from importlib import resources
from pathlib import Path


def sample_capture() -> Path:
    """The bundled sample capture (shipped in the wheel as package data, beside its truth JSON)."""
    return Path(str(resources.files("tcdiag.data").joinpath("samples", "wvu_suburban_overrun_braking.log.xz")))


def run_demo(out_dir, console=None):
    """`tcdiag demo`: the main job on the bundled sample (info, decode, analyze, converter curves, gap)
    into ``out_dir``."""
    from rich.console import Console

    from .jobs.converter import write_curves
    from .jobs.decode import capture_info, decode_to

    con = console or Console()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cap = sample_capture()
    con.print(f"[bold]tcdiag demo[/] on {cap.name}")
    info = capture_info(cap)
    (out / "info.json").write_text(json.dumps(info, indent=2, default=str))
    con.print(f"  {info['frames']} frames, {info['duration_s']:.1f} s, channels {', '.join(info['channels'])}, "
              f"{len(info['unknown_ids'])} unknown ids, {info['skipped']['total']} skipped lines")
    frames, decoded, dbcs, summ = decode_to(out / "decoded", cap, write_frames=True)
    con.print(f"  decoded {len(decoded.signals)} signals: {summ['rows_long']} samples, wide table {summ['rows_wide']} rows at 10 Hz")
    for k, v in summ["files"].items():
        con.print(f"  wrote {v}")
    from .jobs.analyze import run_analyze

    # the fixture's bus has ADVISOR's lookup converter in drive and the physics one in overrun
    # (its truth JSON says so); the analysis uses the same, as it would the real bus's converter
    truth_p = cap.with_name(cap.name.split(".")[0] + ".truth.json")
    conv = json.loads(truth_p.read_text())["ledger"]["converter"] if truth_p.exists() else {"drive": "physics", "overrun": "physics"}
    a, paths = run_analyze(cap, out / "analysis", drive_model=conv["drive"] or "physics", overrun_model=conv["overrun"])
    L = a.ledger
    con.print(f"  analysis: converter loss {L['converter_loss_wh']:,.0f} Wh (overrun {L['by_state']['regime-3']['converter_loss_wh']:,.0f} Wh), "
              f"engine braking {L['engine_braking_wh']:,.0f} Wh, {L['kwh_per_mile']:.2f} kWh/mi")
    if truth_p.exists():
        T = json.loads(truth_p.read_text())["ledger"]
        con.print(f"  against the simulation's truth: converter loss {T['converter_loss_wh']:,.0f} Wh, "
                  f"engine braking {T['sinks']['engine_braking_wh']:,.0f} Wh")
    con.print(f"  wrote {paths['report']}")
    # the seed's story: the sample diagnosed against the baseline model (ADVISOR's lookup converter,
    # the engine pinned at idle): where the gap lies, which effect the model leaves out, how far it shrinks
    from .gap.diagnose import diagnose
    from .jobs.gap import write_gap

    g = diagnose([cap])
    gp = write_gap(out / "gap", g)
    G = g.summary
    w = G["where"][0] if G["where"] else None
    con.print(f"  gap: the baseline model misses {G['gap']['before_pct']:.1f} % of the battery energy"
              + (f", {100 * w['share_of_gap']:.0f} % of it in {w['by'].replace('_', ' ')} = {w['bin']} ({100 * w['share_of_time']:.0f} % of the time)" if w else ""))
    con.print(f"  [bold]gap answer: {G['answer']}[/] (remaining gap {G['gap']['after_pct']:+.1f} %)")
    con.print(f"  wrote {gp['report']}")
    cs = write_curves(out / "converter")
    con.print(f"  converter (TC-210): coupling point SR {cs['coupling_point']:.3f}, stall torque ratio {cs['stall_torque_ratio']:.3f}")
    con.print(f"  wrote {out / 'converter' / 'curves.html'} and the coefficient tables")
    return {"info": info, "decode": summ, "converter": cs, "analysis": paths, "gap": gp}
