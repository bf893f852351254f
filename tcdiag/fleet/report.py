"""`tcdiag fleet report`: one self-contained HTML per district and an index, from the store alone.

The ranking metric is the **pack energy per mile** (kWh/mi drawn from the cells, open-circuit
voltage × current, see :func:`tcdiag.fleet.tasks.pack_energy_wh`): it holds every loss downstream of
the cells, the pack's own resistance included, which the terminal kWh/mi (V·I, shown beside it) misses.
Each bus's figure is the median over its trips.

**Outlier rule** (stated in every report): a bus *stands out* when its median pack kWh/mi lies above
the district median by more than ``max(10 % of the median, 3 × 1.4826 × MAD)``, MAD being the median
absolute deviation of the district's bus medians (a robust σ; the 10 % floor keeps a district of
three near-identical buses from flagging noise). With ``--gap`` run, a bus whose diagnosis names an
effect is flagged too, with the effect and how far the held-out gap shrinks once it is added.
"""

from __future__ import annotations

import csv
import hashlib
import html
import io
import re
import unicodedata
from pathlib import Path
from urllib.parse import quote

import numpy as np

from ..units import S_PER_H
from .store import Store, atomic_write_text

REL_FLOOR = 0.10
MAD_K = 3.0
METRIC = "pack_kwh_per_mile"
MAX_POINTS = 3000     # a district's ranking figure shows every trip up to this many, else each bus's quartiles
TREND_BUSES = 12      # the weekly trend draws every bus up to this many, else the median, the top and the outliers
TOP = 5               # buses named first on the console and in the trend at scale


def _slug(s: str) -> str:
    a = unicodedata.normalize("NFKD", s).encode("ascii", "ignore").decode()
    return re.sub(r"[^A-Za-z0-9_.-]+", "-", a).strip("-.")


def unique_slugs(names) -> dict:
    """A file name stem for each district, never two alike (on a case-insensitive filesystem too): the
    name itself when it is a safe file name, else its ASCII slug and a hash of the name."""
    out, taken = {}, set()
    for n in sorted(names, key=lambda n: (_slug(n) != n, n)):
        base = _slug(n)
        cand = base if base == n and base else f"{base or 'district'}-{hashlib.blake2b(n.encode(), digest_size=3).hexdigest()}"
        k = 2
        while cand.casefold() in taken or cand.casefold() in ("index", "districts"):
            cand = f"{base or 'district'}-{hashlib.blake2b(n.encode(), digest_size=3).hexdigest()}-{k}"
            k += 1
        taken.add(cand.casefold())
        out[n] = cand
    return out


def _none(x):
    return None if x is None or (isinstance(x, float) and not np.isfinite(x)) else x


def _col(df, g, name):
    """A per-bus sum of a trips column an older store may lack (NaN then: not computed)."""
    import pandas as pd

    if name not in df.columns:
        return pd.Series(np.nan, index=g.size().index)
    return g[name].sum(min_count=1)


def bus_table(trips, gaps: dict) -> tuple[list[dict], dict]:
    """One row per bus of a district (a DataFrame of its trips): medians over its trips, the outlier
    rule, the gap answer."""
    import pandas as pd

    df = trips.replace([np.inf, -np.inf], np.nan)
    g = df.groupby("bus", sort=True)
    trac = g.motor_traction_wh.sum(min_count=1)
    dur = g.duration_s.sum()
    t = pd.DataFrame({
        "trips": g.size(), "miles": g.distance_mi.sum(), "hours": dur / S_PER_H,
        "pack_kwh_per_mile": g.pack_kwh_per_mile.median(), "kwh_per_mile": g.kwh_per_mile.median(),
        # shares of the motor's traction work (tcdiag.trace: never above 100 % together); the shares of
        # the net battery energy reached 74 % + 30 % on short city cycles whose regeneration refills the pack
        "converter_loss_share_of_traction_pct": (100 * _col(df, g, "converter_loss_while_motor_drives_wh") / trac).where(trac > 0),
        "engine_braking_share_of_traction_pct": (100 * _col(df, g, "engine_braking_while_motor_drives_wh") / trac).where(trac > 0),
        "overrun_time_share_pct": 100 * g.time_regime_3_s.sum() / dur.clip(lower=1e-9),
        "first_date": g.date.min(), "last_date": g.date.max(),
    })
    rows = []
    for bus, r in t.iterrows():
        d = {"bus": bus, **{k: _none(v.item() if hasattr(v, "item") else v) for k, v in r.items()}}
        d["trips"] = int(d["trips"])
        rows.append(d)
    vals = [r[METRIC] for r in rows if r[METRIC] is not None]
    med = float(np.median(vals)) if vals else None
    mad = float(np.median(np.abs(np.asarray(vals) - med))) if vals else None
    thr = med + max(REL_FLOOR * med, MAD_K * 1.4826 * mad) if vals else None
    for r in rows:
        x = r[METRIC]
        r["vs_district_pct"] = 100 * (x / med - 1) if (x is not None and med) else None
        r["robust_z"] = (x - med) / (1.4826 * mad) if (x is not None and mad) else None
        reasons = []
        if x is not None and thr is not None and x > thr:
            reasons.append(f"{r['vs_district_pct']:+.0f} % kWh/mi")
        gp = gaps.get(r["bus"])
        r["gap_effects"] = gp["effects"] if gp else None
        r["gap_answer"] = (gp["answer"] if not gp["error"] else f"diagnosis failed: {gp['error']}") if gp else None
        r["gap_shrink_pct"] = 100 * gp["objective_shrink_heldout"] if gp and gp["objective_shrink_heldout"] is not None else None
        above = gp.get("objective_shrink_heldout_above_floor") if gp else None  # null in a store of an older version
        r["gap_shrink_above_floor_pct"] = 100 * above if above is not None else None
        r["gap_before_pct"] = gp["gap_before_pct"] if gp else None
        if gp and gp["effects"] and gp["effects"] not in ("none",):
            reasons.append(f"gap: {gp['effects']}")
        r["stands_out"] = "; ".join(reasons)
    rows.sort(key=lambda r: -(r[METRIC] if r[METRIC] is not None else -np.inf))
    for i, r in enumerate(rows, 1):
        r["rank"] = i
    return rows, {"median": med, "mad": mad, "threshold": thr}


def weekly(trips) -> list[dict]:
    """Median pack and terminal kWh/mi and miles per bus per ISO week (a DataFrame of trips)."""
    df = trips.assign(week=trips.week.fillna("unknown")).replace([np.inf, -np.inf], np.nan)
    g = df.groupby(["week", "bus"], sort=True)
    t = g.agg(trips=("key", "size"), pack_kwh_per_mile=("pack_kwh_per_mile", "median"),
              kwh_per_mile=("kwh_per_mile", "median"), miles=("distance_mi", "sum")).reset_index()
    return [{k: _none(v) for k, v in r.items()} for r in t.to_dict("records")]


def _csv(rows: list[dict], cols=None) -> str:
    if not rows:
        return ""
    cols = cols or list(rows[0])
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if r.get(k) is None else (f"{r[k]:.6g}" if isinstance(r[k], float) else r[k])) for k in cols})
    return buf.getvalue()


def _trips_csv(df, cols) -> str:
    """A district's trips as CSV, written by Arrow (50,000 trips in a fraction of a second; numbers at
    full precision)."""
    import pyarrow as pa
    import pyarrow.csv as pcsv

    buf = pa.BufferOutputStream()
    pcsv.write_csv(pa.Table.from_pandas(df[cols], preserve_index=False), buf,
                   write_options=pcsv.WriteOptions(quoting_style="needed"))
    return buf.getvalue().to_pybytes().decode("utf-8")


def _figures(trips, buses, stats, wk):
    import plotly.graph_objects as go

    order = [b["bus"] for b in buses]
    figs = {}
    f = go.Figure()
    f.add_bar(x=order, y=[b[METRIC] for b in buses], name="bus median", marker_color=[
        "#c0392b" if b["stands_out"] else "#2e86c1" for b in buses])
    if len(trips) <= MAX_POINTS:
        f.add_scatter(x=trips.bus.to_numpy(), y=trips[METRIC].to_numpy(), mode="markers", name="trips",
                      marker=dict(color="black", size=7, symbol="circle-open"),
                      text=(trips.date.astype(str) + " " + trips.source_rel.astype(str)).to_numpy())
        title = "Pack energy per mile, buses ranked (bars: bus median; points: every trip)"
    else:  # too many trips to draw one by one: each bus's interquartile range
        q = trips.groupby("bus")[METRIC].quantile([0.25, 0.75]).unstack()
        lo = [q.loc[b, 0.25] if b in q.index else None for b in order]
        hi = [q.loc[b, 0.75] if b in q.index else None for b in order]
        f.add_scatter(x=order, y=[b[METRIC] for b in buses], mode="markers", name="trips' quartiles",
                      marker=dict(color="black", size=4),
                      error_y=dict(type="data", symmetric=False,
                                   array=[(h - b[METRIC]) if h is not None and b[METRIC] is not None else None for h, b in zip(hi, buses)],
                                   arrayminus=[(b[METRIC] - lo_) if lo_ is not None and b[METRIC] is not None else None
                                               for lo_, b in zip(lo, buses)]))
        title = f"Pack energy per mile, buses ranked (bars: bus median; whiskers: its trips' 25-75 %; {len(trips):,} trips)"
    if stats["median"] is not None:
        f.add_hline(y=stats["median"], line_dash="dot", annotation_text="district median")
        f.add_hline(y=stats["threshold"], line_dash="dash", line_color="#c0392b", annotation_text="stands out above")
    f.update_layout(title=title, yaxis_title="kWh/mi (from the cells)",
                    xaxis=dict(categoryorder="array", categoryarray=order), height=420)
    figs["ranking"] = f
    f = go.Figure()
    f.add_bar(x=order, y=[b["converter_loss_share_of_traction_pct"] for b in buses], name="converter loss")
    f.add_bar(x=order, y=[b["engine_braking_share_of_traction_pct"] for b in buses], name="engine braking")
    f.update_layout(barmode="group", title="Converter loss and engine braking while the motor drives, share of the motor's traction work",
                    yaxis_title="% of battery energy", height=380)
    figs["shares"] = f
    f = go.Figure()
    if len(order) <= TREND_BUSES:
        shown, title = order, "Weekly trend (median over the week's trips)"
    else:
        shown = list(dict.fromkeys([b["bus"] for b in buses if b["stands_out"]] + order[:TOP]))
        weeks = sorted({w["week"] for w in wk})
        med = {w: _med(x["pack_kwh_per_mile"] for x in wk if x["week"] == w) for w in weeks} if len(wk) < 20000 else {}
        f.add_scatter(x=weeks, y=[med.get(w) for w in weeks], mode="lines", name="district median of buses",
                      line=dict(color="black", width=3))
        title = (f"Weekly trend: the district's median bus, the {TOP} highest and those that stand out "
                 f"({len(shown)} of {len(order)} buses; every bus in the weekly CSV)")
    by_bus: dict = {}
    for w in wk:
        by_bus.setdefault(w["bus"], []).append(w)
    for b in shown:
        rs = by_bus.get(b, [])
        f.add_scatter(x=[w["week"] for w in rs], y=[w[METRIC] for w in rs], mode="lines+markers", name=b)
    f.update_layout(title=title, yaxis_title="kWh/mi (from the cells)", xaxis_title="ISO week", height=380)
    figs["trend"] = f
    return figs


def _med(x):
    x = np.asarray([v for v in x if v is not None and np.isfinite(v)], float)
    return float(np.median(x)) if x.size else None


def _f(x, d=2, unit=""):
    return "—" if x is None else f"{x:,.{d}f}{unit}"


def render_district(name, trips, buses, stats, wk, figs, files) -> str:
    """One district's self-contained HTML page as a string."""
    e = html.escape
    rows = []
    for b in buses:
        rows.append(f"<tr class='{'out' if b['stands_out'] else ''}'><td>{b['rank']}</td><td class='l'>{e(b['bus'])}</td>"
                    f"<td>{b['trips']}</td><td>{_f(b['miles'], 1)}</td><td>{_f(b['pack_kwh_per_mile'], 3)}</td>"
                    f"<td>{_f(b['kwh_per_mile'], 3)}</td><td>{_f(b['vs_district_pct'], 1, ' %')}</td>"
                    f"<td>{_f(b['converter_loss_share_of_traction_pct'], 1, ' %')}</td><td>{_f(b['engine_braking_share_of_traction_pct'], 1, ' %')}</td>"
                    f"<td>{_f(b['overrun_time_share_pct'], 1, ' %')}</td><td class='l'>{e(b['stands_out'] or '')}</td>"
                    f"<td class='l'>{e(b['gap_answer'] or '—')}</td></tr>")
    out = [b for b in buses if b["stands_out"]]
    outs = "".join(f"<li><b>{e(b['bus'])}</b>: {e(b['stands_out'])}" +
                   (f" — gap diagnosis: {e(b['gap_answer'])}" if b["gap_answer"] else " — gap diagnosis not run (ingest with --gap)")
                   + "</li>" for b in out) or "<li>none</li>"
    from ..jobs.page import figure_blocks, page

    fig_html = figure_blocks(figs)
    dates = [str(trips.date.min()), str(trips.date.max())] if len(trips) else ["—", "—"]
    return page(f"tcdiag fleet — {name}", f"""<p><a href="index.html">← all districts</a></p>
<h1>District {e(name)}</h1>
<p>{len(buses)} buses, {len(trips):,} trips, {_f(sum(b['miles'] for b in buses), 1)} mi, {e(dates[0])} – {e(dates[-1])}.
District median {_f(stats['median'], 3)} kWh/mi from the cells; a bus stands out above {_f(stats['threshold'], 3)} kWh/mi.</p>
<h2>Buses that stand out</h2><ul>{outs}</ul>
<p class="note">Rule: a bus stands out when its median pack kWh/mi (energy drawn from the cells: open-circuit voltage × current,
which holds the pack's own resistance loss; the terminal V·I kWh/mi is shown beside it) exceeds the district median by more than
max({int(REL_FLOOR * 100)} % of the median, {MAD_K:g} × 1.4826 × MAD of the district's bus medians), or when the gap diagnosis
names an effect the model lacks. The shrink is the share of the held-out objective removed once the effect is added.</p>
<h2>Buses ranked</h2>
<table><tr><th>#</th><th class='l'>bus</th><th>trips</th><th>mi</th><th>kWh/mi (cells)</th><th>kWh/mi (terminals)</th>
<th>vs district</th><th>converter loss</th><th>engine braking</th><th>overrun time</th><th class='l'>stands out</th><th class='l'>gap diagnosis</th></tr>
{''.join(rows)}</table>
<p class="note">Converter loss and engine braking while the motor drives, as shares of the motor's traction work (together never
above 100 %; of the net battery energy they reached 74 % + 30 % on short city cycles whose regeneration refills the pack); overrun time: share of the trip time
in regime 3. Tables: {', '.join(f'<a href="{e(quote(Path(p).name))}">{e(Path(p).name)}</a>' for p in files)}.</p>
{''.join(fig_html)}""")


def render_index(dists: list[dict]) -> str:
    """The fleet report's index page as a string."""
    e = html.escape
    rows = "".join(f"<tr><td class='l'><a href='{e(quote(d['file']))}'>{e(d['district'])}</a></td><td>{d['buses']}</td><td>{d['trips']}</td>"
                   f"<td>{_f(d['miles'], 1)}</td><td>{_f(d['median_pack_kwh_per_mile'], 3)}</td><td>{d['stand_out']}</td>"
                   f"<td class='l'>{e(_names(d['stand_out_buses']))}</td></tr>" for d in dists)
    from ..jobs.page import page

    return page("tcdiag fleet report", f"""<h1>Fleet report</h1><p>{len(dists)} districts, {sum(d['buses'] for d in dists)} buses, {sum(d['trips'] for d in dists)} trips.
Table: <a href="districts.csv">districts.csv</a>.</p>
<table><tr><th class='l'>district</th><th>buses</th><th>trips</th><th>mi</th><th>median kWh/mi (cells)</th><th>stand out</th><th class='l'>buses</th></tr>
{rows}</table>""")


BUS_COLS = ["rank", "bus", "trips", "miles", "hours", "pack_kwh_per_mile", "kwh_per_mile", "vs_district_pct", "robust_z",
            "converter_loss_share_of_traction_pct", "engine_braking_share_of_traction_pct", "overrun_time_share_pct", "stands_out", "gap_effects",
            "gap_shrink_pct", "gap_shrink_above_floor_pct", "gap_before_pct", "gap_answer", "first_date", "last_date"]
TRIP_COLS = ["bus", "date", "week", "start_utc", "source_rel", "duration_s", "distance_mi", "pack_kwh_per_mile", "kwh_per_mile",
             "battery_energy_wh", "pack_energy_wh", "converter_loss_wh", "engine_braking_wh", "overrun_time_share", "frames",
             "skipped_lines", "missing_signals", "key"]


def _names(names, k: int = 10) -> str:
    """At most ``k`` names, then how many more."""
    if not names:
        return "—"
    return ", ".join(names[:k]) + (f" (+{len(names) - k} more)" if len(names) > k else "")


REPORT_COLS = list(dict.fromkeys(TRIP_COLS + ["district", "battery_energy_wh", "converter_loss_wh", "engine_braking_wh",
                                              "time_regime_3_s", "duration_s", "distance_mi", "kwh_per_mile", "motor_traction_wh",
                                              "converter_loss_while_motor_drives_wh", "engine_braking_while_motor_drives_wh"]))


def report(store_path, out_dir, districts=None, progress=None) -> dict:
    """Write the fleet report of a store: one HTML per district, an index, CSV tables; returns the
    paths and rankings. Reads only the trips columns it shows, and only the districts asked for."""
    store = Store(store_path)
    names = store.district_names()
    if not names:
        raise_empty(store)
    if districts:
        unknown = sorted(set(districts) - set(names))
        if unknown:
            from .sources import FleetError

            raise FleetError(f"district(s) not in the store: {', '.join(unknown)}; it has {_names(names, 20)}")
        names = [n for n in names if n in set(districts)]
    trips = store.trips(REPORT_COLS, districts=names if districts else None).to_pandas()
    if not len(trips):
        raise_empty(store)
    gaps = {}
    gt = store.gaps()
    for g in gt.to_pylist():
        gaps[(g["district"], g["bus"])] = g
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    slugs = unique_slugs(store.district_names() if districts else names)
    index, written = [], []
    if progress:
        progress.start("report", len(names))
    trips = trips.sort_values(["district", "bus", "date", "start_utc"], na_position="first", kind="stable")
    groups = dict(tuple(trips.groupby("district", sort=False)))
    for name in names:
        tr = groups.get(name)
        if tr is None:
            continue
        tr = tr.reset_index(drop=True)
        buses, stats = bus_table(tr, {b: g for (d, b), g in gaps.items() if d == name})
        wk = weekly(tr)
        slug = slugs[name]
        files = {f"{slug}_buses.csv": _csv(buses, BUS_COLS), f"{slug}_trips.csv": _trips_csv(tr, TRIP_COLS),
                 f"{slug}_weekly.csv": _csv(wk)}
        for fn, text in files.items():
            atomic_write_text(text, out / fn)
        figs = _figures(tr, buses, stats, wk)
        atomic_write_text(render_district(name, tr, buses, stats, wk, figs, list(files)), out / f"{slug}.html")
        written += [str(out / f"{slug}.html")] + [str(out / f) for f in files]
        so = [b["bus"] for b in buses if b["stands_out"]]
        index.append({"district": name, "file": f"{slug}.html", "buses": len(buses), "trips": len(tr),
                      "miles": sum(b["miles"] or 0.0 for b in buses), "median_pack_kwh_per_mile": stats["median"],
                      "stand_out": len(so), "stand_out_buses": so, "ranking": [b["bus"] for b in buses],
                      "buses_table": buses})
        if progress:
            progress.advance()
    atomic_write_text(_csv([{k: (", ".join(v) if isinstance(v, list) else v) for k, v in d.items() if k not in ("ranking", "buses_table")}
                            for d in index]), out / "districts.csv")
    atomic_write_text(render_index(index), out / "index.html")
    written += [str(out / "index.html"), str(out / "districts.csv")]
    return {"index": str(out / "index.html"), "files": written, "districts": index, "unreadable": store.problems}


def raise_empty(store):
    """Raise the error for a store without trips."""
    from .sources import FleetError

    raise FleetError(f"{store.root}: no trips in the store yet (fleet status shows what failed)")
