"""The command line: every command run as a user would, outputs checked."""

import json
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from tcdiag.cli import app
from tcdiag.jobs.decode import file_sha256
from conftest import needs_shared

HERE = Path(__file__).resolve().parent
REAL = HERE.parents[1] / "shared" / "real"
SAMPLE = HERE.parent / "fixtures" / "candumps" / "wvu_suburban_overrun_braking.log.xz"
runner = CliRunner()


def run(*args):
    r = runner.invoke(app, [str(a) for a in args])
    return r


@needs_shared(not (REAL / "j1939_truck_1.log").exists(), reason=f"the real truck capture is not at {REAL / 'j1939_truck_1.log'} (the shared data beside the checkout)")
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


def test_domain_errors_name_keywords_and_the_cli_its_flags(tmp_path):
    """The domain names an option by its keyword (tcdiag.errors.option); the library's message says
    the keyword, the command line's (one capture, or each of a batch in batch.json) the flag."""
    from tcdiag.converter.tables import solve_point
    from tcdiag.errors import IndeterminateModeError

    with pytest.raises(IndeterminateModeError) as ei:
        solve_point("known-torques", "physics", None, {"tau_i": 100.0, "tau_t": 100.0})
    assert str(ei.value).endswith("(known-turbine: tau_t omega_t, known-impeller: tau_i omega_i, or known-speeds: omega_i omega_t).")
    assert "\x1f" not in str(ei.value) and "--" not in str(ei.value)
    from tcdiag.fixtures import BAD_LINES

    bad, good = tmp_path / "bad.log", tmp_path / "good.log"
    bad.write_text(BAD_LINES)
    good.write_text(BAD_LINES.splitlines()[0] + "\n")
    r = run("decode", bad, good, "-o", tmp_path / "o", "--strict")
    assert r.exit_code == 1, r.output
    res = {Path(x["capture"]).name: x for x in json.loads((tmp_path / "o" / "batch.json").read_text())["results"]}
    assert res["bad.log"]["error"].endswith("(--strict)") and "\x1f" not in res["bad.log"]["error"]
    assert res["good.log"]["ok"]


def test_converter_solve_json_and_errors():
    r = run("converter", "solve", "--mode", "known-speeds", "--wi", "1000rpm", "--wt", "1500rpm", "--json")
    assert r.exit_code == 0, r.output
    d = json.loads(r.output)
    assert d["regime"] == 3 and d["tau_i"] < 0 and d["loss"] > 0 and d["sr"] == pytest.approx(1.5)
    r = run("converter", "solve", "--mode", "known-torques", "--ti", "100", "--tt", "100")
    assert r.exit_code == 2 and "torque ratio is identically 1" in r.output
    assert "(known-turbine: --tt --wt, known-impeller: --ti --wi, or known-speeds: --wi --wt)." in r.output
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


def _commands(group=None, prefix=()):
    """Every command of the app, from typer's own command tree (a new command is covered here)."""
    import typer.main

    group = group or typer.main.get_command(app)
    for name, cmd in sorted(group.commands.items()):
        if hasattr(cmd, "commands"):
            yield from _commands(cmd, prefix + (name,))
        else:
            yield prefix + (name,)


def test_every_command_has_help_with_examples():
    cmds = list(_commands())
    assert len(cmds) >= 16, cmds
    for cmd in cmds:
        r = run(*cmd, "--help")
        assert r.exit_code == 0 and "Example" in r.output, cmd


def test_help_starts_without_numpy_and_the_command_keeps_numpys_huge_pages_off():
    """`tcdiag --help` imports no numpy (about 0.15 s of its start); the command's process still turns
    numpy's transparent huge pages off (tcdiag._tuning), whether numpy comes after the tuning or
    before it, and leaves a user's own NUMPY_MADVISE_HUGEPAGE alone."""
    import os
    import subprocess
    import sys

    def py(code, **env):
        e = {k: v for k, v in os.environ.items() if k not in ("NUMPY_MADVISE_HUGEPAGE", "TCDIAG_NO_MALLOPT")}
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env={**e, **env}, timeout=120)
        assert r.returncode == 0, r.stderr
        return r.stdout.split()

    helped = py("import sys\nsys.argv = ['tcdiag', '--help']\nfrom tcdiag.cli import main\ntry:\n    main()\n"
                "except SystemExit:\n    pass\nprint('numpy' in sys.modules)")
    assert helped[-1] == "False"
    probe = "from numpy._core import multiarray\nprint(multiarray._set_madvise_hugepage(True))"  # returns the setting it replaces
    tune = "from tcdiag._tuning import tune_malloc\ntune_malloc()\n"
    assert py(probe) == ["True"]  # numpy's own default on this kernel: the probe sees a change
    assert py(tune + probe) == ["False"]  # tuned before numpy is imported
    assert py("import numpy\n" + tune + probe) == ["False"]  # numpy imported first
    assert py(tune + probe, NUMPY_MADVISE_HUGEPAGE="1") == ["True"]  # the user's choice stands


def test_analyze_json_equals_the_library(tmp_path):
    from tcdiag.analysis.analyze import analyze_capture

    r = run("analyze", SAMPLE, "-o", tmp_path / "a", "--json")
    assert r.exit_code == 0, r.output
    d = json.loads(r.output)
    lib = analyze_capture(SAMPLE)[0].ledger
    assert d["ledger"]["converter_loss_wh"] == pytest.approx(lib["converter_loss_wh"], rel=1e-12)
    assert d["ledger"]["engine_braking_wh"] == pytest.approx(lib["engine_braking_wh"], rel=1e-12)
    for k in ("report", "states", "ledger", "slip_areas", "motor_map"):
        assert Path(d["files"][k]).exists(), k
    assert (tmp_path / "a" / "tcdiag-run.json").exists()
    r = run("analyze", SAMPLE, "-o", tmp_path / "b", "--drive-model", "advisor-lookup", "--json")
    d2 = json.loads(r.output)
    assert d2["ledger"]["method"]["drive_model"] == "advisor-lookup"
    assert d2["ledger"]["converter_loss_wh"] != d["ledger"]["converter_loss_wh"]


def test_simulate_json_compare_and_out(tmp_path):
    r = run("simulate", "--cycle", "cbd_bus", "-e", "converter_overrun", "--json")
    assert r.exit_code == 0, r.output
    L = json.loads(r.output)
    assert L["cycle"] == "cbd_bus" and "converter_overrun" in L["effects"] and abs(L["closure_error_pct"]) < 0.5
    r = run("simulate", "--cycle", "cbd_bus", "--compare", "engine_braking", "-o", tmp_path / "cmp", "--json")
    assert r.exit_code == 0, r.output
    d = json.loads((tmp_path / "cmp" / "compare.json").read_text())
    assert set(d["formulations"]) == {"seed", "physical"} and d["effect"] == "engine_braking"
    r = run("simulate", "--cycle", "cbd_bus", "-o", tmp_path / "sim")
    assert r.exit_code == 0 and (tmp_path / "sim" / "trace.parquet").exists()
    r = run("simulate", "--cycle", "nope")
    assert r.exit_code == 2


def test_synth_then_info_counts_the_frames_it_wrote(tmp_path):
    p = tmp_path / "s.log.gz"
    r = run("synth", "--cycle", "cbd_bus", "-o", p, "--seed", "4", "--bus", "b-9", "--district", "d-1")
    assert r.exit_code == 0, r.output
    truth = json.loads((tmp_path / "s.truth.json").read_text())
    assert truth["bus"] == "b-9" and truth["district"] == "d-1"
    r = run("info", p, "--json")
    assert json.loads(r.output)["frames"] == truth["synth"]["frames"]


def test_replay_and_live_on_a_virtual_bus(tmp_path):
    """replay plays a capture onto python-can's virtual bus; live (quiet) on another virtual channel
    ends after --duration with its JSON summary; a bad interface is a one-line error."""
    import lzma

    cut = tmp_path / "cut.log"
    cut.write_bytes(b"".join(lzma.open(SAMPLE).readlines()[:3000]))
    r = run("replay", cut, "-i", "virtual", "-c", "cli-replay", "--rate", "0")
    assert r.exit_code == 0 and "sent 3,000 frames" in r.output, r.output
    r = run("live", "-i", "virtual", "-c", "cli-live", "--duration", "0.5", "--quiet", "--vehicle", "ic_bus_phev",
            "--record", tmp_path / "rec.log", "-o", tmp_path / "live")
    assert r.exit_code == 0, r.output
    d = json.loads(r.output)
    assert d["stats"]["received"] == 0 and d["record"].endswith("rec.log")
    r = run("live", "-i", "nosuch", "-c", "x", "--duration", "0.1", "--quiet")
    assert r.exit_code == 2 and "unknown CAN interface" in r.output


def test_gap_diagnose_json():
    trips = [HERE.parent / "fixtures" / "candumps" / f"{c}_overrun_braking.log.xz" for c in ("wvu_suburban", "udds_hdv")]
    r = run("gap", "diagnose", *trips, "--effects", "engine_braking,accessory_load", "--json", "--workers", "1")
    assert r.exit_code == 0, r.output
    d = json.loads(r.output)
    assert "engine_braking" in d["effects"] and d["gap"]["after_pct"] is not None


@needs_shared(not (REAL / "j1939_truck_1.log").exists(), reason=f"the real truck capture is not at {REAL / 'j1939_truck_1.log'} (the shared data beside the checkout)")
def test_real_truck_by_spn_and_not_computed_shown_as_dash(tmp_path):
    """The truck's own DBC names its signals its own way: they reach the analysis by SPN; what the
    capture cannot give is shown as not computed (—), never as 0, and no figure is claimed."""
    r = run("info", REAL / "j1939_truck_1.log", "--dbc", REAL / "j1939_demo.dbc", "--json")
    cs = json.loads(r.output)["canonical_signals"]
    assert cs["engine_speed_rpm"].startswith("SPN 190") and cs["vehicle_speed_kph"].startswith("SPN 84")
    r = run("analyze", REAL / "j1939_truck_1.log", "--dbc", REAL / "j1939_demo.dbc", "-o", tmp_path / "a")
    assert r.exit_code == 0, r.output
    assert "converter loss — Wh, engine braking — Wh, — kWh/mi" in r.output
    assert "no figure" in r.output and "engine_speed_rpm is missing" not in r.output


def test_demo_the_readmes_first_command(tmp_path):
    """`make demo` is `tcdiag demo`: every output the README lists is written, the frames counted
    are the lines of the sample, and the analysis agrees with the sample's truth (the simulation
    that wrote the capture) where the demo's default models are the simulation's. The gap
    diagnosis's numbers are tests/test_gap.py's business."""
    import lzma

    from tcdiag.demo import sample_capture

    out = tmp_path / "demo"
    r = run("demo", "--out", out)
    assert r.exit_code == 0, r.output
    for f in ("info.json", "decoded/signals.parquet", "decoded/wide.parquet", "decoded/frames.parquet",
              "analysis/report.html", "analysis/states.parquet", "analysis/ledger.json", "analysis/plotly.min.js",
              "converter/curves.csv", "converter/coefficients.csv", "converter/curves.html", "gap/report.html"):
        assert (out / f).stat().st_size > 0, f
    cap = sample_capture()
    lines = lzma.decompress(cap.read_bytes()).count(b"\n")
    assert json.loads((out / "info.json").read_text())["frames"] == lines
    truth = json.loads(cap.with_name(cap.name.split(".")[0] + ".truth.json").read_text())["ledger"]
    got = json.loads((out / "analysis" / "ledger.json").read_text())["ledger"]
    assert got["distance_mi"] == pytest.approx(truth["distance_mi"], rel=1e-3)
    assert got["battery_energy_wh"] == pytest.approx(truth["battery_energy_wh"], rel=0.01)
    # the demo analyzes with the defaults (the TC-210's physics model everywhere); the sample was
    # simulated with that model in overrun, so overrun loss and engine braking are comparable
    assert truth["converter"]["overrun"] == "physics"
    assert got["by_state"]["regime-3"]["converter_loss_wh"] == pytest.approx(truth["by_state"]["regime-3"]["converter_loss_wh"], rel=0.05)
    assert got["engine_braking_wh"] == pytest.approx(truth["sinks"]["engine_braking_wh"], rel=0.05)
    assert "against the simulation's truth" in r.output and "gap answer" in r.output
