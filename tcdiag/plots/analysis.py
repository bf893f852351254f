"""Figures of an analyzed capture (plotly): the seed's Fig 1-4, 1-5, 4-5, 4-6 and the converter curves."""

from __future__ import annotations

import numpy as np
import plotly.graph_objects as go
from plotly.subplots import make_subplots

from ..units import J_PER_WH, W_PER_KW, rpm_to_rad_s

COLORS = {"regime-1": "#1f77b4", "regime-2": "#2ca02c", "regime-3": "#d62728", "locked": "#7f7f7f",
          "no-flow": "#bcbd22", "neutral": "#9467bd", "shifting": "#8c564b", "unknown": "#cccccc"}


def _decimate(df, n=20000):
    if len(df) <= n:
        return df
    return df.iloc[:: int(np.ceil(len(df) / n))]


def slip_areas(states, vehicle) -> go.Figure:
    """Seed Fig 1-4: engine rpm against motor rpm, coloured by converter state, gear lines, slip areas."""
    s = _decimate(states)
    fig = go.Figure()
    for name, g in s.groupby("state", observed=True):
        if len(g) == 0:
            continue
        fig.add_trace(go.Scattergl(x=g.motor_speed_rpm, y=g.engine_speed_rpm, mode="markers", name=str(name),
                                   marker=dict(size=3, color=COLORS.get(str(name), "#000"), opacity=0.6)))
    mmax = float(np.nanmax(states.motor_speed_rpm)) if np.isfinite(states.motor_speed_rpm).any() else 3000.0
    red = vehicle.motor.reduction
    idle = vehicle.engine.idle_rpm
    xs = np.linspace(0, mmax * 1.05, 50)
    for k, r in enumerate(vehicle.driveline.gear_ratios, start=1):
        fig.add_trace(go.Scatter(x=xs, y=xs / red * r, mode="lines", name=f"gear {k} (no slip)",
                                 line=dict(dash="dot", width=1, color="#444"), showlegend=(k == 1)))
        # slip (overrun) area of the gear: turbine above the idling impeller, below the no-slip line
        x0 = idle * red / r
        if x0 < mmax * 1.05 and k <= 2:
            xa = np.linspace(x0, mmax * 1.05, 20)
            fig.add_trace(go.Scatter(x=np.concatenate([xa, xa[::-1]]), y=np.concatenate([np.full(xa.size, idle), xa[::-1] / red * r]),
                                     fill="toself", mode="lines", line=dict(width=0), fillcolor="rgba(214,39,40,0.08)",
                                     name=f"overrun area, gear {k}"))
    fig.add_hline(y=idle, line=dict(color="#d62728", width=1, dash="dash"), annotation_text="idle")
    fig.update_layout(title="Converter slip areas (seed Fig 1-4): engine speed against motor speed",
                      xaxis_title="motor speed (rpm)", yaxis_title="engine speed (rpm)", template="plotly_white",
                      yaxis_range=[0, max(2800, float(np.nanmax(states.engine_speed_rpm) if np.isfinite(states.engine_speed_rpm).any() else 0) * 1.05)])
    return fig


def motor_map(states, vehicle) -> go.Figure:
    """Seed Fig 1-5: motor torque against speed, the envelope, and the engine-braking secondary curve."""
    s = _decimate(states)
    eb = s.engine_braking_w > 1000.0
    fig = go.Figure()
    fig.add_trace(go.Scattergl(x=s.motor_speed_rpm[~eb], y=s.motor_torque_nm[~eb], mode="markers", name="samples",
                               marker=dict(size=3, color="#1f77b4", opacity=0.4)))
    fig.add_trace(go.Scattergl(x=s.motor_speed_rpm[eb], y=s.motor_torque_nm[eb], mode="markers",
                               name="engine braking > 1 kW", marker=dict(size=4, color="#d62728", opacity=0.7)))
    m = vehicle.motor
    w = np.linspace(1, max(3500.0, float(np.nanmax(states.motor_speed_rpm)) if np.isfinite(states.motor_speed_rpm).any() else 3500.0), 200)
    om = rpm_to_rad_s(w)
    for kw, name in ((m.continuous_kw, "continuous"), (m.peak_kw, "peak")):
        t = np.minimum(m.max_torque_nm, kw * W_PER_KW / om)
        fig.add_trace(go.Scatter(x=w, y=t, mode="lines", name=f"{name} envelope ({kw:.0f} kW)", line=dict(color="#333", dash="dash" if name == "peak" else "solid")))
        fig.add_trace(go.Scatter(x=w, y=-t, mode="lines", showlegend=False, line=dict(color="#333", dash="dash" if name == "peak" else "solid")))
    # the secondary curve: binned median torque of the samples where the motor drives against engine braking
    sub = states[(states.engine_braking_w > 1000.0) & (states.motor_torque_nm > 0)]
    if len(sub) > 20:
        bins = np.linspace(np.nanmin(sub.motor_speed_rpm), np.nanmax(sub.motor_speed_rpm), 25)
        idx = np.digitize(sub.motor_speed_rpm, bins)
        xs, ys = [], []
        for b in np.unique(idx):
            g = sub[idx == b]
            if len(g) >= 5:
                xs.append(float(np.nanmedian(g.motor_speed_rpm)))
                ys.append(float(np.nanmedian(g.motor_torque_nm)))
        fig.add_trace(go.Scatter(x=xs, y=ys, mode="lines+markers", name="engine-braking secondary curve",
                                 line=dict(color="#d62728", width=3)))
    fig.update_layout(title="Motor map with the engine-braking curve (seed Fig 1-5)", xaxis_title="motor speed (rpm)",
                      yaxis_title="motor torque (N·m)", template="plotly_white")
    return fig


def operating_points(states, curves: dict, model_name: str = "") -> go.Figure:
    """Logged operating points over the converter's TR/SR and K/SR curves.

    ``curves``: ``sr``, ``tr`` and ``k_rpm`` (K-factor in rpm/√N·m) arrays of the converter model
    and geometry that produced the points (:func:`tcdiag.converter.models.model_curves`): plots take
    data, they do not build models."""
    sr, tr_c, k_c = curves["sr"], curves["tr"], curves["k_rpm"]
    s = _decimate(states[np.isfinite(states.speed_ratio) & (states.speed_ratio < 2.5)])
    fig = make_subplots(rows=1, cols=2, subplot_titles=("torque ratio vs speed ratio", "K-factor vs speed ratio"))
    fig.add_trace(go.Scatter(x=sr, y=tr_c, mode="lines", name=f"{model_name} TR", line=dict(color="#333")), row=1, col=1)
    fig.add_trace(go.Scatter(x=sr, y=k_c, mode="lines", name=f"{model_name} K", line=dict(color="#333")), row=1, col=2)
    with np.errstate(divide="ignore", invalid="ignore"):
        tr = s.turbine_torque_nm / s.impeller_torque_nm
        k = np.where(s.impeller_torque_nm > 0, s.engine_speed_rpm / np.sqrt(np.abs(s.impeller_torque_nm)), np.nan)
    fig.add_trace(go.Scattergl(x=s.speed_ratio, y=tr, mode="markers", name="samples TR", marker=dict(size=3, color="#d62728", opacity=0.4)), row=1, col=1)
    fig.add_trace(go.Scattergl(x=s.speed_ratio, y=k, mode="markers", name="samples K", marker=dict(size=3, color="#1f77b4", opacity=0.4)), row=1, col=2)
    fig.update_xaxes(title_text="speed ratio SR")
    fig.update_yaxes(title_text="TR", row=1, col=1)
    fig.update_yaxes(title_text="K (rpm/√N·m)", row=1, col=2)
    fig.update_layout(title="Operating points on the converter characteristics", template="plotly_white")
    return fig


def cumulative_loss(states) -> go.Figure:
    """Seed Fig 4-5: cumulative converter loss and engine braking over the trip."""
    t = states.timestamp_s - states.timestamp_s.iloc[0]
    dt = float(np.median(np.diff(states.timestamp_s))) if len(states) > 1 else 0.1
    fig = make_subplots(specs=[[{"secondary_y": True}]])
    fig.add_trace(go.Scatter(x=t, y=np.nancumsum(np.nan_to_num(states.converter_loss_w)) * dt / J_PER_WH, name="converter loss (Wh)"))
    fig.add_trace(go.Scatter(x=t, y=np.nancumsum(np.nan_to_num(states.engine_braking_w)) * dt / J_PER_WH, name="engine braking (Wh)"))
    fig.add_trace(go.Scatter(x=t, y=states.vehicle_speed_kph, name="vehicle speed (km/h)", line=dict(color="#aaa", width=1)), secondary_y=True)
    fig.update_layout(title="Cumulative converter loss and engine braking (seed Fig 4-5)", xaxis_title="time (s)", template="plotly_white")
    fig.update_yaxes(title_text="energy (Wh)", secondary_y=False)
    fig.update_yaxes(title_text="speed (km/h)", secondary_y=True)
    return fig


def loss_burst(states, burst) -> go.Figure:
    """Seed Fig 4-6: the largest loss burst against vehicle speed (and motor and engine speed)."""
    t0 = states.timestamp_s.iloc[0]
    if burst:
        lo, hi = burst["start_s"] - 10, burst["end_s"] + 10
        s = states[(states.timestamp_s >= lo) & (states.timestamp_s <= hi)]
    else:
        s = states.iloc[:0]
    t = s.timestamp_s - t0
    # power above; below, road speed (km/h, left) and the converter's two shaft speeds (rpm, right):
    # one unit per axis, each axis titled
    fig = make_subplots(rows=2, cols=1, shared_xaxes=True, vertical_spacing=0.08, row_heights=[0.55, 0.45],
                        specs=[[{}], [{"secondary_y": True}]])
    fig.add_trace(go.Scatter(x=t, y=s.converter_loss_w / W_PER_KW, name="converter loss (kW)", line=dict(color="#d62728")), row=1, col=1)
    fig.add_trace(go.Scatter(x=t, y=s.engine_braking_w / W_PER_KW, name="engine braking (kW)", line=dict(color="#ff7f0e")), row=1, col=1)
    fig.add_trace(go.Scatter(x=t, y=s.vehicle_speed_kph, name="vehicle speed (km/h)", line=dict(color="#333")),
                  row=2, col=1, secondary_y=False)
    fig.add_trace(go.Scatter(x=t, y=s.engine_speed_rpm, name="engine = impeller speed (rpm)", line=dict(color="#2ca02c", dash="dot")),
                  row=2, col=1, secondary_y=True)
    fig.add_trace(go.Scatter(x=t, y=s.turbine_speed_rpm, name="turbine speed (rpm)", line=dict(color="#1f77b4", dash="dot")),
                  row=2, col=1, secondary_y=True)
    title = "Largest converter loss burst (seed Fig 4-6)"
    if burst:
        title += f": {burst['energy_wh']:.1f} Wh at {burst['start_s'] - t0:.0f} s"
    fig.update_layout(title=title, template="plotly_white", height=650)
    fig.update_yaxes(title_text="power (kW)", row=1, col=1)
    fig.update_yaxes(title_text="vehicle speed (km/h)", row=2, col=1, secondary_y=False)
    fig.update_yaxes(title_text="shaft speed (rpm)", row=2, col=1, secondary_y=True)
    fig.update_xaxes(title_text="time (s)", row=2, col=1)
    return fig
