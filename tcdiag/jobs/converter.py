"""`tcdiag converter curves`: characteristic curves, coefficient tables, fast-vs-exact errors."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd

from ..converter import curvefit as CF
from ..converter.geometry import load_geometry
from ..converter.tables import coefficient_comparison
from ..converter.validation import characteristic_curves, error_bands, fast_vs_exact


def write_curves(out_dir: str | Path, geometry=None, speeds_rpm=(800.0, 1200.0, 1600.0, 2000.0)) -> dict:
    """Write CSVs and Plotly HTML of the converter's characteristics. Returns the paths written."""
    from ..plots.converter import curves_figure, error_figure

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    geom = load_geometry(geometry)
    curves = characteristic_curves(geom, speeds_rpm=speeds_rpm)
    paths = {}
    p = out / "curves.csv"
    curves.to_csv(p, index=False)
    paths["curves_csv"] = p
    coef = coefficient_comparison(geom)
    p = out / "coefficients.csv"
    coef.to_csv(p, index=False)
    paths["coefficients_csv"] = p
    errs = {}
    for fast in ("curvefit", "seed-curvefit"):
        e = fast_vs_exact(geom, fast=fast)
        p = out / f"fast_vs_exact_{fast}.csv"
        e.to_csv(p, index=False)
        paths[f"errors_{fast}_csv"] = p
        b = error_bands(e)
        p = out / f"error_bands_{fast}.csv"
        b.to_csv(p, index=False)
        paths[f"error_bands_{fast}_csv"] = p
        errs[fast] = e
    fig = curves_figure(curves, geom.name)
    p = out / "curves.html"
    fig.write_html(p, include_plotlyjs=True)
    paths["curves_html"] = p
    fig = error_figure(errs)
    p = out / "fast_vs_exact.html"
    fig.write_html(p, include_plotlyjs=True)
    paths["errors_html"] = p
    p = out / "coefficients.md"
    p.write_text(coefficients_markdown(coef))
    paths["coefficients_md"] = p
    summary = {
        "geometry": geom.name,
        "coupling_point": float(CF.generate(geom).coupling_point),
        "stall_torque_ratio": float(curves[(curves.model == "physics") & (curves.sr == 0)].tr.iloc[0]),
        "files": {k: str(v) for k, v in paths.items()},
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def coefficients_markdown(coef: pd.DataFrame) -> str:
    """The regenerated and published curve-fit coefficients as a Markdown table."""
    lines = ["| fit | regime | a (regen / seed) | b (regen / seed) | c (regen / seed) | R² (regen / seed) |", "|---|---|---|---|---|---|"]
    for r in coef.itertuples():
        lines.append(
            f"| {r.label} | {r.regime} | {r.regenerated_a:.4g} / {r.published_a:.4g} | {r.regenerated_b:.4g} / {r.published_b:.4g} "
            f"| {r.regenerated_c:.4g} / {r.published_c:.4g} | {r.regenerated_r2:.4f} / {r.published_r2:.4f} |"
        )
    return "\n".join(lines) + "\n"
