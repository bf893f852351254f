"""`tcdiag gap diagnose -o DIR`: gap.json, residuals.parquet and one self-contained report.html."""

from __future__ import annotations

import html
import json
from pathlib import Path

import numpy as np

from .. import __version__
from ..units import W_PER_KW


def _figures(g):
    import plotly.graph_objects as go
    from plotly.subplots import make_subplots

    s = g.summary
    figs = {}
    gap = s["gap"]
    # waterfall: baseline gap -> each accepted effect -> remainder (held-out objective)
    steps = [("baseline gap", gap["objective_before"], "absolute")]
    rem = gap["objective_before"]
    for e in [e for e in s["effects"] if e not in ("none", "unexplained")] or list(s.get("partial_effects") or []):
        r = next((x for x in s["ranking"] if x["effect"] == e), None)
        frac = r["heldout_shrink"] if r else 0.0
        if len(steps) > 1:  # the second effect: what is left after the pair
            after = gap["objective_after_heldout"]
            steps.append((f"+ {e}", -(rem - after), "relative"))
            rem = after
        else:
            d = frac * gap["objective_before"]
            steps.append((f"+ {e}", -d, "relative"))
            rem -= d
    steps.append(("remainder", gap["objective_after_heldout"], "total"))
    figs["waterfall"] = go.Figure(go.Waterfall(x=[a for a, _, _ in steps], y=[b for _, b, _ in steps], measure=[c for _, _, c in steps]))
    figs["waterfall"].update_layout(title="Held-out gap (objective J): baseline through each accepted effect to the remainder",
                                    yaxis_title="J (sum of squared scaled residuals)", template="plotly_white")
    # where: share of gap beside share of time, per bin
    w = s["where"][:12]
    fw = go.Figure()
    lab = [f"{r['by']}: {r['bin']}" for r in w]
    fw.add_trace(go.Bar(y=lab, x=[r["share_of_gap"] for r in w], orientation="h", name="share of gap"))
    fw.add_trace(go.Bar(y=lab, x=[r["share_of_time"] for r in w], orientation="h", name="share of time"))
    fw.update_layout(title="Where the gap lies (bins with the most gap beyond their time)", barmode="group", template="plotly_white",
                     yaxis=dict(autorange="reversed"), xaxis_title="share")
    figs["where"] = fw
    # the top segments: logged and simulated battery power and motor torque
    for i, seg in enumerate(s["segments"][:3]):
        tr = g.traces.get(seg["trip"])
        if tr is None:
            continue
        t = 0.5 * (tr["t"][1:] + tr["t"][:-1])
        m = (t >= seg["start_s"] - 15) & (t <= seg["end_s"] + 15)
        f = make_subplots(rows=2, cols=1, shared_xaxes=True, subplot_titles=("battery power (kW)", "motor torque (N·m)"))
        for key, col, nm in (("logged", "#111", "logged"), ("before", "#d62728", "simulated, baseline"), ("after", "#2ca02c", "simulated, with the effects")):
            src = tr[key]
            if src is None:
                continue
            for row, ch, sc in ((1, "battery_terminal_power_w", 1 / W_PER_KW), (2, "motor_torque_nm", 1.0)):
                y = src.get(ch)
                if y is None:
                    continue
                f.add_trace(go.Scatter(x=t[m], y=np.asarray(y)[m] * sc, name=nm, line=dict(color=col, width=1.5), showlegend=row == 1), row=row, col=1)
        f.update_layout(title=f"Segment {i + 1}: {seg['trip']} {seg['start_s']:.0f}–{seg['end_s']:.0f} s ({seg['residual_wh']:+.1f} Wh)",
                        template="plotly_white", xaxis2_title="time in trip (s)")
        figs[f"segment_{i + 1}"] = f
    return figs


def write_gap(out_dir, g) -> dict:
    """Write gap.json, residuals.parquet and report.html into ``out_dir``; their paths."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {}
    p = out / "gap.json"
    p.write_text(json.dumps(g.summary, indent=2, default=float))
    paths["gap"] = str(p)
    t = pa.Table.from_pandas(g.residuals, preserve_index=False)
    t = t.replace_schema_metadata({b"tcdiag.tcdiag_version": __version__.encode(), b"tcdiag.effects": json.dumps(g.summary["effects"]).encode()})
    pq.write_table(t, out / "residuals.parquet", compression="zstd")
    paths["residuals"] = str(out / "residuals.parquet")
    figs = _figures(g)
    rp = out / "report.html"
    rp.write_text(render(g, figs))
    paths["report"] = str(rp)
    return paths


def _f(x, d=1, unit=""):
    if x is None or (isinstance(x, float) and not np.isfinite(x)):
        return "—"
    return f"{x:,.{d}f}{(' ' + unit) if unit else ''}"


def render(g, figs) -> str:
    """The gap diagnosis report.html (self-contained) as a string."""
    s = g.summary
    gap = s["gap"]
    rows = "\n".join(
        f"<tr><td>{html.escape(r['effect'])}</td><td>{html.escape(', '.join(f'{k} = {v:.4g}' for k, v in r['params'].items()) or '—')}</td>"
        f"<td>{html.escape(', '.join(f'[{a:.4g}, {b:.4g}]' for a, b in r['param_interval'].values()) or '—')}</td>"
        f"<td>{r['train_shrink']:.2f}</td><td>{r['heldout_shrink']:.2f}</td><td>{_f(r.get('heldout_shrink_helped'), 2)}</td>"
        f"<td>{'yes' if r['accepted'] else 'no'}</td></tr>"
        for r in s["ranking"])
    trips = "\n".join(
        f"<tr><td>{html.escape(t['trip'])}</td><td>{_f(t['miles'], 2)}</td><td>{_f(t['logged_wh'], 0)}</td><td>{_f(t['before_wh'], 0)}</td>"
        f"<td>{_f(t['after_wh'], 0)}</td><td>{_f(t['kwh_per_mile_logged'], 3)}</td><td>{_f(t['kwh_per_mile_sim_before'], 3)}</td>"
        f"<td>{_f(t['kwh_per_mile_sim_after'], 3)}</td></tr>" for t in s["trips"])
    where = "\n".join(f"<tr><td>{html.escape(w['by'])}</td><td>{html.escape(w['bin'])}</td><td>{w['share_of_gap']:.2f}</td>"
                      f"<td>{w['share_of_time']:.2f}</td><td>{w['residual_wh']:+.0f}</td></tr>" for w in s["where"])
    segs = "\n".join(f"<tr><td>{html.escape(x['trip'])}</td><td>{x['start_s']:.0f}</td><td>{x['end_s']:.0f}</td><td>{x['residual_wh']:+.1f}</td></tr>"
                     for x in s["segments"])
    from .page import figure_blocks, page

    fig_html = figure_blocks(figs)
    notes = "".join(f"<li>{html.escape(n)}</li>" for n in s["notes"])
    return page("tcdiag gap diagnosis", f"""<h1>Sim-to-real gap diagnosis</h1>
<p class="answer" id="answer">{html.escape(s['answer'])}</p>
<p>Effects: <b id="effects">{html.escape(', '.join(s['effects']))}</b>. Held out: {html.escape(s['holdout'])}. Vehicle preset: {html.escape(s['vehicle'])}.
Compared channels: {html.escape(', '.join(s['channels_compared']))}.</p>
<h2>How far the gap shrinks ({html.escape(gap['metric'])})</h2>
<table id="gap"><tr><th></th><th>before</th><th>after</th></tr>
<tr><td>gap (logged − simulated), Wh</td><td>{_f(gap['before'], 0)}</td><td>{_f(gap['after'], 0)}</td></tr>
<tr><td>gap, % of logged</td><td>{_f(gap['before_pct'], 1)}</td><td>{_f(gap['after_pct'], 1)}</td></tr>
<tr><td>kWh/mi logged / simulated</td><td>{_f(gap['kwh_per_mile_logged'], 3)} / {_f(gap['kwh_per_mile_sim_before'], 3)}</td><td>{_f(gap['kwh_per_mile_logged'], 3)} / {_f(gap['kwh_per_mile_sim_after'], 3)}</td></tr>
<tr><td>objective J (held out)</td><td>{_f(gap['objective_before'], 0)}</td><td>{_f(gap['objective_after_heldout'], 0)}</td></tr></table>
<h2>Per trip</h2><table><tr><th>trip</th><th>mi</th><th>logged Wh</th><th>gap before Wh</th><th>gap after Wh</th><th>kWh/mi logged</th><th>sim before</th><th>sim after</th></tr>{trips}</table>
<h2>Which effect</h2><table id="ranking"><tr><th>effect</th><th>fitted</th><th>90 % interval</th><th>train shrink</th><th>held-out shrink</th><th>held-out, with the bands' help (the ranking)</th><th>accepted</th></tr>{rows}</table>
<h2>Where</h2><table id="where"><tr><th>by</th><th>bin</th><th>share of gap</th><th>share of time</th><th>battery Wh</th></tr>{where}</table>
<h2>Top segments</h2><table><tr><th>trip</th><th>start s</th><th>end s</th><th>battery Wh</th></tr>{segs}</table>
{''.join(fig_html)}
<h2>Notes</h2><ul>{notes}</ul>
<p>tcdiag {__version__}; method: docs/gap.md.</p>""")
