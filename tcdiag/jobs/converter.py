"""`tcdiag converter curves`: characteristic curves, coefficient tables, fast-vs-exact errors."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd

from ..converter import curvefit as CF
from ..converter.geometry import load_geometry
from ..converter.tables import coefficient_comparison
from ..converter.characteristics import characteristic_curves, error_bands, fast_vs_exact


def write_curves(out_dir: str | Path, geometry=None, speeds_rpm=(800.0, 1200.0, 1600.0, 2000.0)) -> dict:
    """Write CSVs and Plotly HTML of the converter's characteristics. Returns the paths written."""
    from ..plots.converter import curves_figure, error_figure

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    geom = load_geometry(geometry)
    curves = characteristic_curves(geom, speeds_rpm=speeds_rpm)
    paths = {}

    def csv(df, name, key):
        paths[key] = out / name
        df.to_csv(paths[key], index=False)

    def html(fig, name, key):
        paths[key] = out / name
        fig.write_html(paths[key], include_plotlyjs=True)

    csv(curves, "curves.csv", "curves_csv")
    coef = coefficient_comparison(geom)
    csv(coef, "coefficients.csv", "coefficients_csv")
    errs = {}
    for fast in ("curvefit", "seed-curvefit"):
        e = fast_vs_exact(geom, fast=fast)
        csv(e, f"fast_vs_exact_{fast}.csv", f"errors_{fast}_csv")
        csv(error_bands(e), f"error_bands_{fast}.csv", f"error_bands_{fast}_csv")
        errs[fast] = e
    html(curves_figure(curves, geom.name), "curves.html", "curves_html")
    html(error_figure(errs), "fast_vs_exact.html", "errors_html")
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
