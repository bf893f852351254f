"""Converter characteristic figures (seed Fig 3-5, 3-6) and fast-vs-exact errors (Fig 3-9, 3-11, 3-14)."""

from __future__ import annotations

import plotly.graph_objects as go
from plotly.colors import qualitative
from plotly.subplots import make_subplots

PALETTE = qualitative.Plotly


def _colours(keys) -> dict:
    """One fixed colour per legend entry, the same in every panel (plotly's automatic colours go on
    counting across panels, so a legend entry's colour is right only in the first)."""
    return {k: PALETTE[i % len(PALETTE)] for i, k in enumerate(keys)}


def curves_figure(curves, title: str = "") -> go.Figure:
    """TR, K-factor, efficiency and loss against SR of the converter models (seed Fig 3-5, 3-6)."""
    panels = [("tr", "torque ratio TR"), ("k_factor_rpm_per_sqrt_nm", "K-factor ω_i/√τ_i (rpm/√N·m)"),
              ("q_m3_s", "flow Q (m³/s)"), ("efficiency", "efficiency"), ("loss_w", "loss (W)"),
              ("tau_t_nm", "turbine torque τ_t (N·m)")]
    fig = make_subplots(rows=3, cols=2, subplot_titles=[p[1] for p in panels], horizontal_spacing=0.1, vertical_spacing=0.08)
    dash = {"physics": "solid", "advisor-lookup": "dot"}
    colour = _colours(sorted({rpm for rpm in curves.impeller_rpm}))  # by impeller speed; the model by its dash
    for i, (col, _) in enumerate(panels):
        r, c = divmod(i, 2)
        for (model, rpm), g in curves.groupby(["model", "impeller_rpm"]):
            y = g[col]
            if col == "efficiency":
                y = y.clip(-0.2, 1.2)
            fig.add_trace(go.Scatter(x=g.sr, y=y, mode="lines", name=f"{model} {rpm:.0f} rpm",
                                     legendgroup=f"{model}{rpm}", showlegend=(i == 0),
                                     line=dict(dash=dash.get(model, "dash"), color=colour[rpm])), row=r + 1, col=c + 1)
        fig.update_xaxes(title_text="speed ratio SR", row=r + 1, col=c + 1)
    fig.update_layout(title=f"Torque converter characteristics — {title}", height=1100, template="plotly_white")
    return fig


def error_figure(errors: dict) -> go.Figure:
    """Fast-versus-exact relative errors of the curve-fit modes against SR (seed Fig 3-9, 3-11, 3-14)."""
    cols = [("known_turbine_omega_i", "known turbine: ω_i"), ("known_turbine_tau_i", "known turbine: τ_i"),
            ("known_impeller_omega_t", "known impeller: ω_t"), ("known_impeller_tau_t", "known impeller: τ_t"),
            ("known_speeds_tau_i", "known speeds: τ_i"), ("known_speeds_tau_t", "known speeds: τ_t")]
    fig = make_subplots(rows=3, cols=2, subplot_titles=[c[1] for c in cols], vertical_spacing=0.08)
    colour = _colours(list(errors))
    for i, (col, _) in enumerate(cols):
        r, c = divmod(i, 2)
        for name, e in errors.items():
            fig.add_trace(go.Scatter(x=e.sr, y=100 * e[col], mode="lines+markers", marker=dict(size=3, color=colour[name]),
                                     line=dict(color=colour[name]), name=name, legendgroup=name, showlegend=(i == 0)),
                          row=r + 1, col=c + 1)
        fig.update_yaxes(title_text="error (%)", range=[-25, 25], row=r + 1, col=c + 1)
        fig.update_xaxes(title_text="SR", row=r + 1, col=c + 1)
    fig.update_layout(title="Fast (curve-fit) modes against the exact physics, ω_i = 150 rad/s", height=1000, template="plotly_white")
    return fig
