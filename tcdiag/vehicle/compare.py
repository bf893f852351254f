"""`tcdiag simulate --compare EFFECT`: the baseline against the baseline with an effect, both ways."""

from __future__ import annotations

from .model import simulate

SEED = {
    "cycle": "wvu_suburban",
    "converter_loss_wh": {"lookup": 36.0, "model": 683.0},
    "share_of_battery_pct": {"lookup": 0.3, "model": 6.2},
    "battery_kwh": {"lookup": 11.0, "model": 11.4},
    "mpg": {"lookup": 9.1, "model": 8.8},
    "kwh_per_mile": {"expected": 1.0, "in_service": 1.5},
}

KEYS = ("converter_loss_wh", "converter_loss_share_of_battery_pct", "converter_loss_share_of_traction_pct", "battery_cell_kwh",
        "kwh_per_mile", "mpg")


def summary(ledger: dict) -> dict:
    """The entries a baseline-against-effect comparison prints, from a simulation ledger."""
    s = ledger["sinks"]
    out = {k: ledger[k] for k in KEYS}
    out.update(
        engine_braking_wh=s["engine_braking_wh"],
        converter_loss_overrun_wh=ledger["by_state"]["regime-3"]["converter_loss_wh"],
        converter_loss_at_stops_wh=ledger["by_state"]["stall-at-stop"]["converter_loss_wh"],
        converter_loss_while_motor_drives_wh=ledger["converter_loss_while_motor_drives_wh"],
        engine_braking_while_motor_drives_wh=ledger["engine_braking_while_motor_drives_wh"],
        overrun_time_s=ledger["by_state"]["regime-3"]["time_s"],
        closure_error_pct=ledger["closure_error_pct"],
        cycle_following_rms_mph=ledger["cycle_following_rms_mph"],
    )
    return out


def compare(cycle: str = "wvu_suburban", effect: str = "converter_overrun", base_effects=(), vehicle=None) -> dict:
    """Both formulations, baseline and with the effect; the seed's published figures beside them."""
    name = cycle if isinstance(cycle, str) else "logged trace"
    res = {"cycle": name, "effect": effect, "seed": SEED if name == "wvu_suburban" else None, "formulations": {}}
    for form in ("seed", "physical"):
        base = simulate(cycle, vehicle, effects=list(base_effects), formulation=form)
        eff = simulate(cycle, vehicle, effects=list(base_effects) + [effect], formulation=form)
        b, e = summary(base.ledger), summary(eff.ledger)
        res["formulations"][form] = {
            "baseline": b, "with_effect": e,
            "ratio_converter_loss": e["converter_loss_wh"] / b["converter_loss_wh"] if b["converter_loss_wh"] > 0 else None,
            "ledgers": {"baseline": base.ledger, "with_effect": eff.ledger},
        }
    return res
