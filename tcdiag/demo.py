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

    # what a user runs: the defaults (the TC-210's physics model in every regime), never the model
    # the sample's truth file says it was synthesized with
    a, paths = run_analyze(cap, out / "analysis")
    L = a.ledger
    bs = L["by_state"]
    con.print(f"  analysis: converter loss {L['converter_loss_wh']:,.0f} Wh (overrun {bs['regime-3']['converter_loss_wh']:,.0f} Wh, "
              f"drive {bs['regime-1']['converter_loss_wh'] + bs['regime-2']['converter_loss_wh']:,.0f} Wh, "
              f"stalled at stops {bs['stall-at-stop']['converter_loss_wh']:,.0f} Wh), "
              f"engine braking {L['engine_braking_wh']:,.0f} Wh, {L['kwh_per_mile']:.2f} kWh/mi")
    truth_p = cap.with_name(cap.name.split(".")[0] + ".truth.json")
    if truth_p.exists():  # the answer is printed beside the result, never used to compute it
        T = json.loads(truth_p.read_text())["ledger"]
        tb = T["by_state"]
        con.print(f"  against the simulation's truth: overrun {tb['regime-3']['converter_loss_wh']:,.0f} Wh, "
                  f"engine braking {T['sinks']['engine_braking_wh']:,.0f} Wh; in total {T['converter_loss_wh']:,.0f} Wh, because the "
                  f"sample was simulated with {T['converter']['drive']} in drive and at stops (the seed's ADVISOR model) where the "
                  f"analysis uses the TC-210's physics model, as a real converter behaves")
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
