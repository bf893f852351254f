"""The command line: every command run as a user would, outputs checked."""

import json
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from tcdiag.cli import app
from tcdiag.decode.pipeline import file_sha256
from conftest import needs_shared

HERE = Path(__file__).resolve().parent
REAL = HERE.parents[1] / "shared" / "real"
SAMPLE = HERE.parent / "fixtures" / "candumps" / "wvu_suburban_overrun_braking.log.xz"
runner = CliRunner()


def run(*args):
    r = runner.invoke(app, [str(a) for a in args])
    return r


@needs_shared(not (REAL / "j1939_truck_1.log").exists(), reason="shared data not found")
def test_info_json_counts_frames():
    r = run("info", REAL / "j1939_truck_1.log", "--dbc", REAL / "j1939_demo.dbc", "--json")
    assert r.exit_code == 0, r.output
    d = json.loads(r.output)
    assert d["frames"] == 57849
    assert d["duration_s"] == pytest.approx(127.19, abs=0.01)
    eec1 = [x for x in d["ids"] if x["id"] == "0x0CF00400"][0]
    assert eec1["message"] == "EEC1" and eec1["rate_hz"] == pytest.approx(100.0, rel=0.01)
    assert d["skipped"]["total"] == 0 and d["unknown_frames"] == 57849 - 12719 - 1272


def test_decode_writes_parquet_with_metadata(tmp_path):
    out = tmp_path / "out"
    r = run("decode", SAMPLE, "-o", out, "--frames", "--json")
    assert r.exit_code == 0, r.output
    for name in ("signals.parquet", "wide.parquet", "frames.parquet"):
        t = pq.read_table(out / name)
        md = t.schema.metadata
        assert md[b"tcdiag.capture_sha256"].decode() == file_sha256(SAMPLE)
        dbc = json.loads(md[b"tcdiag.dbc"])
        assert [x["name"] for x in dbc] == ["j1939_bus.dbc", "enova_hybrid.dbc"]
        assert md[b"tcdiag.tcdiag_version"]
    wide = pq.read_table(out / "wide.parquet").to_pandas()
    assert {"engine_speed_rpm", "motor_torque_nm", "trans_input_speed_rpm", "battery_soc_pct"} <= set(wide.columns)
    assert abs(wide.timestamp_s.diff().dropna().median() - 0.1) < 1e-6  # epoch seconds: ulp 2.4e-7
    long = pq.read_table(out / "signals.parquet").to_pandas()
    assert set(long.columns) == {"timestamp_s", "signal", "value", "label", "message", "channel", "source"}
    assert set(long[long.message == "EEC1"].source.unique()) == {0}
    assert long[long.message == "MOTOR_STATUS"].source.isna().all()


def test_decode_strict_fails_on_bad_lines(tmp_path):
    from tcdiag.fixtures import BAD_LINES

    p = tmp_path / "bad.log"
    p.write_text(BAD_LINES)
    r = run("decode", p, "-o", tmp_path / "o")
    assert r.exit_code == 0 and "skipped" in r.output
    r = run("decode", p, "-o", tmp_path / "o2", "--strict")
    assert r.exit_code == 2 and "--strict" in r.output


def test_converter_solve_json_and_errors():
    r = run("converter", "solve", "--mode", "known-speeds", "--wi", "1000rpm", "--wt", "1500rpm", "--json")
    assert r.exit_code == 0, r.output
    d = json.loads(r.output)
    assert d["regime"] == 3 and d["tau_i"] < 0 and d["loss"] > 0 and d["sr"] == pytest.approx(1.5)
    r = run("converter", "solve", "--mode", "known-torques", "--ti", "100", "--tt", "100")
    assert r.exit_code == 2 and "torque ratio is identically 1" in r.output
    r = run("converter", "solve", "--mode", "known-speeds", "--wi", "1000", "--wt", "5rpm")
    assert r.exit_code != 0 and "unit" in r.output


def test_converter_curves_writes_everything(tmp_path):
    r = run("converter", "curves", "-o", tmp_path, "--json")
    assert r.exit_code == 0, r.output
    d = json.loads(r.output)
    assert d["stall_torque_ratio"] == pytest.approx(2.05, abs=0.01)
    for f in ("curves.csv", "curves.html", "coefficients.csv", "coefficients.md", "fast_vs_exact.html",
              "error_bands_curvefit.csv", "error_bands_seed-curvefit.csv"):
        assert (tmp_path / f).stat().st_size > 100


def test_every_command_has_help_with_examples():
    for cmd in (["info"], ["decode"], ["demo"], ["converter", "solve"], ["converter", "curves"]):
        r = run(*cmd, "--help")
        assert r.exit_code == 0 and "Example" in r.output, cmd
