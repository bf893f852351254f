"""Bad input, as users give it: exit code, one-line message, and every intact frame kept.

Table-driven over the cases of issue 13, each run as a user runs it (the CLI as a process), plus a
property test: shuffled blocks of lines, a cut anywhere, one bad timestamp — the frame count equals
the intact lines, counted independently of the reader.
"""

from __future__ import annotations

import bz2
import gzip
import json
import lzma
import signal
import subprocess
import sys
import time
import zlib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tcdiag.capture import read_capture

ROOT = Path(__file__).resolve().parents[1]
FIX = ROOT / "fixtures" / "candumps"
BASE = FIX / "wvu_suburban_baseline.log.xz"
TCDIAG = [sys.executable, "-m", "tcdiag.cli"]


@pytest.fixture(scope="module")
def lines():
    return lzma.open(BASE).read().splitlines(keepends=True)


def run(*args, timeout=180):
    return subprocess.run(TCDIAG + [str(a) for a in args], capture_output=True, text=True, timeout=timeout)


def one_line_error(r, pattern):
    assert r.returncode == 2, (r.returncode, r.stderr)
    err = r.stderr.strip()
    assert "Traceback" not in err and err.count("\n") == 0, err
    assert pattern.lower() in err.lower(), err


def _ts(line: bytes) -> float:
    return float(line[1:line.index(b")")])


def _with_ts(line: bytes, t: float) -> bytes:
    return b"(%.6f)" % t + line[line.index(b")") + 1:]


def _cut_text(comp: bytes, kind: str) -> bytes:
    """What a decompressor gives from a cut file, by the standard library's incremental objects."""
    if kind == "gz":
        return zlib.decompressobj(wbits=31).decompress(comp)
    if kind == "xz":
        return lzma.LZMADecompressor().decompress(comp)
    return bz2.BZ2Decompressor().decompress(comp)


# -- errors: exit 2, one line, says what is wrong ------------------------------------------------

def test_errors_are_one_line(tmp_path, lines):
    log = tmp_path / "cap.log"
    log.write_bytes(b"".join(lines[:5000]))
    rnd = np.random.default_rng(3).bytes(40000)
    (tmp_path / "afile").write_text("x")
    empty = tmp_path / "empty"
    empty.mkdir()
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "mine.txt").write_text("the user's own file")
    cases = [
        (("info", tmp_path), "is a folder"),
        (("analyze", empty, "-o", tmp_path / "o"), "no captures in"),  # a folder is a batch; an empty one an error
        (("decode", log, "--dbc", tmp_path, "-o", tmp_path / "o"), "is a folder"),
        (("decode", log, "-o", tmp_path / "afile"), "is a file"),
        (("analyze", log, "-o", tmp_path / "afile"), "is a file"),
        (("analyze", log, "-o", foreign), "--force"),
        (("info", "--format", "asc", log), "not a Vector ASC file"),
        (("live", "-i", "nosuch", "-c", "x", "--duration", "1"), "unknown CAN interface"),
        (("replay", log, "-i", "nosuch", "-c", "x"), "python-can has:"),
        # a socketcan channel that does not exist (or a kernel without CAN): what to do, not an errno
        (("live", "-i", "socketcan", "-c", "vcan97", "--duration", "1", "--quiet"), "ip link add dev vcan97 type vcan"),
    ]
    for ext, msg in ((".asc", "not a Vector ASC file"), (".trc", "not a PEAK TRC file"), (".csv", "not a python-can CSV file"),
                     (".log", "cannot tell the capture format")):
        p = tmp_path / f"random{ext}"
        p.write_bytes(rnd)
        cases.append((("info", p), msg))
    p = tmp_path / "random.bin"
    p.write_bytes(rnd)
    cases.append((("info", "--format", "candump-log", p), "not a candump -l log"))
    for args, msg in cases:
        one_line_error(run(*args), msg)
    assert (foreign / "mine.txt").exists() and len(list(foreign.iterdir())) == 1
    r = run("analyze", log, "-o", foreign, "--force")
    assert r.returncode == 0, r.stderr
    assert (foreign / "mine.txt").exists() and (foreign / "report.html").exists()


# -- data kept: the frame count is the intact lines ----------------------------------------------

@pytest.mark.parametrize("kind", ["gz", "xz", "bz2"])
def test_cut_compressed_capture_keeps_the_frames_before_the_cut(tmp_path, lines, kind):
    text = b"".join(lines[:60000])
    comp = {"gz": gzip.compress, "xz": lzma.compress, "bz2": bz2.compress}[kind](text)
    cut = comp[: int(len(comp) * 0.6)]
    p = tmp_path / f"cut.log.{kind}"
    p.write_bytes(cut)
    intact = _cut_text(cut, kind).count(b"\n")
    assert 20000 < intact < 60000
    r = run("info", p, "--json")
    assert r.returncode == 0, r.stderr
    i = json.loads(r.stdout)
    assert i["frames"] == intact
    assert "ended" in (i["ended_early"] or "") or "Compressed file ended" in (i["ended_early"] or "")
    r = run("info", p)
    assert "file ended early" in r.stdout


def test_compressed_asc_reads_like_the_plain_one(tmp_path, lines):
    import can

    fr = read_capture(BASE)
    asc = tmp_path / "x.asc"
    with can.ASCWriter(str(asc)) as w:
        for i in range(3000):
            w.on_message_received(can.Message(timestamp=float(fr.timestamp_s[i]), arbitration_id=int(fr.arbitration_id[i]),
                                              is_extended_id=bool(fr.is_extended[i]), data=bytes(fr.data[i, : fr.dlc[i]]), channel=0))
    gz = tmp_path / "x.asc.gz"
    gz.write_bytes(gzip.compress(asc.read_bytes()))
    a, b = read_capture(asc), read_capture(gz)
    assert len(a) == len(b) == 3000
    assert np.array_equal(a.data, b.data) and np.array_equal(a.arbitration_id, b.arbitration_id)


@pytest.mark.parametrize("case", ["future_line", "swapped_blocks", "clock_step_back", "merged_out_of_order"])
def test_bad_clock_keeps_every_frame_and_the_analysis(tmp_path, lines, case):
    n = len(lines)
    a = list(lines)
    if case == "future_line":  # one line's clock a week ahead: it dropped 83 % of a capture before
        k = int(n * 0.17)
        a[k] = _with_ts(a[k], _ts(a[k]) + 7 * 86400)
    elif case == "swapped_blocks":
        i, j = int(n * 0.3), int(n * 0.6)
        a = a[:i] + a[j:] + a[i:j]
    elif case == "clock_step_back":  # the RTC reset by an hour half-way
        k = n // 2
        a = a[:k] + [_with_ts(x, _ts(x) - 3600) for x in a[k:]]
    else:
        k = n // 2
        a = a[k:] + a[:k]
    p = tmp_path / f"{case}.log"
    p.write_bytes(b"".join(a))
    r = run("info", p, "--json")
    assert r.returncode == 0, r.stderr
    i = json.loads(r.stdout)
    assert i["frames"] == n and i["skipped"]["total"] == 0
    assert "no frame dropped" in i["clock"]["summary"]
    r = run("analyze", p, "-o", tmp_path / "out", "--json")
    assert r.returncode == 0, r.stderr
    L = json.loads(r.stdout)["ledger"]
    r0 = run("analyze", BASE, "-o", tmp_path / "out0", "--json")
    L0 = json.loads(r0.stdout)["ledger"]
    assert L["distance_mi"] == pytest.approx(L0["distance_mi"], rel=2e-3)
    assert L["duration_s"] == pytest.approx(L0["duration_s"], rel=2e-3)
    assert L["converter_loss_wh"] == pytest.approx(L0["converter_loss_wh"], rel=5e-3)
    assert any("clock:" in x for x in json.loads(r.stdout)["notes"])


def test_interrupt_leaves_the_earlier_outputs(tmp_path):
    import lzma

    out = tmp_path / "out"
    assert run("analyze", BASE, "-o", out).returncode == 0
    before = (out / "tcdiag-run.json").read_text()
    files = sorted(p.name for p in out.iterdir())
    # a capture long enough (5 x 607k frames, the clock stepping back between copies) that the
    # interrupt lands while the run works, however fast the machine
    big = tmp_path / "long.log"
    big.write_bytes(lzma.decompress((FIX / "wvu_suburban_overrun_braking.log.xz").read_bytes()) * 5)
    p = subprocess.Popen(TCDIAG + ["analyze", str(big), "-o", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(1.5)
    p.send_signal(signal.SIGINT)
    o, e = p.communicate(timeout=60)
    if p.returncode == 0:  # the machine finished first: nothing to check about an interrupt
        pytest.skip("the analysis of 3 M frames finished before the interrupt 1.5 s in: nothing left to interrupt on this machine")
    assert p.returncode == 130, e
    assert e.strip().count("\n") == 0 and "interrupted" in e and "Traceback" not in e
    assert (out / "tcdiag-run.json").read_text() == before
    assert sorted(p.name for p in out.iterdir()) == files


def test_rerun_removes_the_earlier_runs_files(tmp_path):
    out = tmp_path / "out"
    assert run("decode", BASE, "-o", out, "--frames").returncode == 0
    assert (out / "frames.parquet").exists()
    assert run("decode", BASE, "-o", out).returncode == 0
    assert not (out / "frames.parquet").exists() and (out / "signals.parquet").exists()
    assert not list(out.glob(".tcdiag-tmp-*"))


# -- property: every intact frame is kept --------------------------------------------------------

@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_property_intact_frames_kept(lines, data, tmp_path_factory):
    start = data.draw(st.integers(0, len(lines) - 400))
    block = list(lines[start: start + 300])
    nb = data.draw(st.integers(1, 6))
    cuts = sorted(data.draw(st.lists(st.integers(1, 299), min_size=nb - 1, max_size=nb - 1, unique=True)))
    parts = [block[a:b] for a, b in zip([0] + cuts, cuts + [300])]
    order = data.draw(st.permutations(range(len(parts))))
    a = [x for k in order for x in parts[k]]
    if data.draw(st.booleans()):
        k = data.draw(st.integers(0, len(a) - 1))
        a[k] = _with_ts(a[k], data.draw(st.floats(0, 2e9)))
    text = b"".join(a)
    cut = data.draw(st.integers(0, len(text)))
    text = text[:cut] if data.draw(st.booleans()) else text
    d = tmp_path_factory.mktemp("prop")
    p = d / "p.log"
    p.write_bytes(text)
    intact = text.count(b"\n")
    if intact == 0:
        return
    fr = read_capture(p)
    assert len(fr) == intact
    assert np.all(np.diff(fr.timestamp_s) >= 0)
