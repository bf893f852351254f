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


# == issue 24: nothing lost, nothing leaked, nothing outside its folder ===========================
#
# Every case: the input made here, the command run as a process, its exit status and one line, no
# traceback, nothing outside the output folder touched, and no process or /dev/shm file left.

TAG_ENV = "TCDIAG_TEST_TAG"


def _env(tag=None, **extra):
    import os

    env = dict(os.environ, TCDIAG_CACHE_DIR="off", **extra)
    if tag:
        env[TAG_ENV] = tag
    return env


def tagged(tag: str) -> list[int]:
    """Live processes whose environment carries the tag (the command and every child it made)."""
    key = f"{TAG_ENV}={tag}".encode()
    pids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                env = (d / "environ").read_bytes()
            except OSError:
                continue
            if key in env.split(b"\0"):
                pids.append(int(d.name))
    return pids


def shm_of(pid: int) -> list[str]:
    return sorted(p.name for p in Path("/dev/shm").glob(f"tcdiag-{pid}-*"))


def snapshot(root: Path, skip: Path | None = None) -> dict:
    """Every entry under root (symbolic links not followed): kind, size and content hash."""
    import hashlib
    import os
    import stat as st_

    out = {}
    for dirpath, dirnames, filenames in os.walk(root, followlinks=False):
        for name in dirnames + filenames:
            p = Path(dirpath) / name
            if skip is not None and (p == skip or skip in p.parents):
                continue
            s = os.lstat(p)
            kind = "link" if st_.S_ISLNK(s.st_mode) else "dir" if st_.S_ISDIR(s.st_mode) else "file"
            h = hashlib.sha256(p.read_bytes()).hexdigest() if kind == "file" else (os.readlink(p) if kind == "link" else "")
            out[p.relative_to(root).as_posix()] = (kind, s.st_size if kind == "file" else 0, h)
    return out


def one_line(r, code, pattern):
    err = r.stderr.strip()
    assert r.returncode == code, (r.returncode, r.stderr[-3000:])
    assert "Traceback" not in r.stderr and err.count("\n") == 0, err
    assert pattern.lower() in err.lower(), err


def run_env(*args, env=None, timeout=300, **kw):
    return subprocess.run(TCDIAG + [str(a) for a in args], capture_output=True, text=True, timeout=timeout,
                          env=env or _env(), **kw)


@pytest.fixture(scope="module")
def small_log(tmp_path_factory, lines):
    p = tmp_path_factory.mktemp("small") / "small.log"
    p.write_bytes(b"".join(lines[:3000]))
    return p


@pytest.fixture(scope="module")
def big_log(tmp_path_factory, lines):
    """120 MB of plain candump log: read by the split reader (forked workers, /dev/shm)."""
    p = tmp_path_factory.mktemp("big") / "big.log"
    text = b"".join(lines)
    with open(p, "wb") as f:
        for _ in range(4):
            f.write(text)
    return p


# -- output folders: one rule for every command ----------------------------------------------------

def _manifest(d: Path, files: dict):
    d.mkdir(parents=True, exist_ok=True)
    (d / "tcdiag-run.json").write_text(json.dumps({"command": "x", "files": files}))


def _listing(rel, size=5):
    return {rel: {"bytes": size, "sha256": "0" * 64}}


def test_output_folder_never_reaches_outside(tmp_path, small_log):
    """The previous run's manifest, a user's folder or link named like an output, a batch name of
    dots, a user's batch.json, index.html, report.html, ledger.json: refused (exit 2, one line) or
    kept inside the folder, and nothing outside it changes."""
    import os

    log = small_log
    cases = []

    def case(name, setup, args, code, msg, check=None):
        cases.append((name, setup, args, code, msg, check))

    def victim(root):
        (root / "victim.txt").write_text("the user's file")
        return root / "victim.txt"

    def dotdot(o, root):
        victim(root)
        _manifest(o, _listing("../victim.txt", 15))
    case("manifest lists ../", dotdot, ["decode", log, "-o", "{o}"], 2, "not a tcdiag run manifest")

    def absolute(o, root):
        v = victim(root)
        _manifest(o, _listing(str(v), 15))
    case("manifest lists an absolute path", absolute, ["analyze", log, "-o", "{o}"], 2, "not a tcdiag run manifest")

    def through_link(o, root):
        victim(root)
        o.mkdir()
        os.symlink(root, o / "sub")
        _manifest(o, _listing("sub/victim.txt", 15))
    case("manifest path through a link", through_link, ["decode", log, "-o", "{o}"], 2, "symbolic link")

    def garbage(o, root):
        o.mkdir()
        (o / "tcdiag-run.json").write_text("{not json")
    case("manifest not JSON", garbage, ["decode", log, "-o", "{o}"], 2, "not a tcdiag run manifest")

    def foreign_json(o, root):
        o.mkdir()
        (o / "tcdiag-run.json").write_text(json.dumps({"files": ["../victim.txt"]}))
    case("manifest of another layout", foreign_json, ["decode", log, "-o", "{o}"], 2, "not a tcdiag run manifest")

    def user_dir(o, root):
        (o / "signals.parquet").mkdir(parents=True)
        (o / "signals.parquet" / "part-0.parquet").write_text("a user's dataset")
    case("--force and a user's folder named signals.parquet", user_dir, ["decode", log, "-o", "{o}", "--force"], 2,
         "never replaces a folder")

    def user_dir_in_ours(o, root):
        _manifest(o, {})
        (o / "report.html").mkdir()
        (o / "report.html" / "mine").write_text("x")
    case("a folder named report.html in a tcdiag folder", user_dir_in_ours, ["analyze", log, "-o", "{o}"], 2, "is a folder")

    def link_output(o, root):
        v = victim(root)
        _manifest(o, {})
        os.symlink(v, o / "wide.parquet")
    case("a symbolic link named wide.parquet", link_output, ["decode", log, "-o", "{o}", "--force"], 2, "symbolic link")

    def unlisted(o, root):
        _manifest(o, {})
        (o / "wide.parquet").write_text("the user's, not tcdiag's")
    case("a file tcdiag did not write", unlisted, ["decode", log, "-o", "{o}"], 2, "no tcdiag run wrote it")

    def user_batch(o, root):
        o.mkdir()
        (o / "batch.json").write_text("the user's batch.json")
    case("a user's batch.json", user_batch, ["decode", log, log, "-o", "{o}"], 2, "--force")

    def user_index(o, root):
        _manifest(o, {})
        (o / "index.html").write_text("the user's index.html")
    case("fleet report over a user's index.html", user_index, ["fleet", "report", "{root}/nostore", "-o", "{o}"], 2,
         "no tcdiag run wrote it")

    def user_report(o, root):
        o.mkdir()
        (o / "report.html").write_text("the user's report.html")
    case("gap diagnose over a user's report.html", user_report, ["gap", "diagnose", log, "-o", "{o}"], 2, "--force")

    def user_ledger(o, root):
        _manifest(o, {})
        (o / "ledger.json").write_text("the user's ledger.json")
    case("simulate over a user's ledger.json", user_ledger, ["simulate", "--cycle", "cbd_bus", "-o", "{o}"], 2,
         "no tcdiag run wrote it")

    def synth_dir(o, root):
        (o / "s.log").mkdir(parents=True)
        (o / "s.log" / "mine").write_text("a user's folder named like the capture")
    case("synth over a folder named like its capture", synth_dir, ["synth", "-c", "cbd_bus", "-o", "{o}/s.log"], 2, "is a folder")

    def synth_link(o, root):
        v = victim(root)
        o.mkdir()
        os.symlink(v, o / "s.truth.json")
    case("synth's truth JSON a symbolic link", synth_link, ["synth", "-c", "cbd_bus", "-o", "{o}/s.log"], 2, "symbolic link")

    def synth_ok(o, root):
        o.mkdir()
        (o / "notes.txt").write_text("mine")
        (o / "s.log").write_text("an earlier capture of that name: replaced, the command line names it")

    def synth_ok_check(o, root):
        assert sorted(p.name for p in o.iterdir()) == ["notes.txt", "s.log", "s.truth.json"]
        assert (o / "notes.txt").read_text() == "mine" and (o / "s.log").read_bytes().startswith(b"(")
        assert json.loads((o / "s.truth.json").read_text())["capture"] == "s.log"
    case("synth writes its capture and truth beside a user's file", synth_ok, ["synth", "-c", "cbd_bus", "-o", "{o}/s.log"], 0, "",
         synth_ok_check)

    def fleet_user(o, root):
        o.mkdir()
        (o / "notes.txt").write_text("mine")
    case("fleet demo into a user's folder", fleet_user, ["fleet", "demo", "-o", "{o}"], 2, "is not empty")

    def fleet_file(o, root):
        o.write_text("a file")
    case("fleet demo into a file", fleet_file, ["fleet", "demo", "-o", "{o}"], 2, "is a file")

    def dots(o, root):
        (root / "caps").mkdir()
        (root / "caps" / "...log").write_bytes(log.read_bytes())
        (root / "caps" / "batch.json.log").write_bytes(log.read_bytes())

    def dots_check(o, root):
        names = sorted(p.name for p in o.iterdir())
        assert names == ["batch.json", "capture", "capture_batch.json", "tcdiag-run.json"], names
        assert (o / "capture" / "signals.parquet").exists()
    case("batch captures named ...log and batch.json.log", dots, ["decode", "{root}/caps/...log", "{root}/caps/batch.json.log", "-o", "{o}"], 0, "",
         dots_check)

    for name, setup, args, code, msg, check in cases:
        root = tmp_path / name.replace(" ", "_").replace("/", "_")
        root.mkdir()
        o = root / "out"
        setup(o, root)
        before_out = snapshot(root)
        outside = {k: v for k, v in before_out.items() if not (k == "out" or k.startswith("out/"))}
        args = [str(a).replace("{o}", str(o)).replace("{root}", str(root)) for a in args]
        r = run_env(*args)
        if code:
            one_line(r, code, msg)
            assert snapshot(root) == before_out, name  # refused: nothing anywhere changed
        else:
            assert r.returncode == 0, (name, r.stderr)
            check(o, root)
        after = snapshot(root)
        assert {k: v for k, v in after.items() if not (k == "out" or k.startswith("out/"))} == outside, name
        assert not list(o.glob(".tcdiag-tmp-*")) if o.exists() else True, name


def test_named_files_and_in_place_folders_leave_nothing_of_a_failed_run(tmp_path):
    """RunFiles (synth -o CAPTURE): a failed run leaves the earlier file and no temporary folder, a
    completed one moves its files in, a file it does not name is refused, the folder is locked
    against a RunDir; InPlaceDir (fleet demo -o): a failed run removes what it wrote and the folder
    it made, a completed one writes no manifest (a later run must not remove the store it made), a
    non-empty folder is refused."""
    from tcdiag.outdir import InPlaceDir, OutputDirError, RunDir, RunFiles

    d = tmp_path / "caps"
    d.mkdir()
    (d / "s.log").write_text("old")
    names = ("s.log", "s.truth.json")
    with pytest.raises(RuntimeError):
        with RunFiles(d / "s.log", names) as tmp:
            (tmp / "s.log").write_text("new")
            raise RuntimeError("the run fails")
    assert sorted(p.name for p in d.iterdir()) == ["s.log"] and (d / "s.log").read_text() == "old"
    with RunFiles(d / "s.log", names) as tmp:
        (tmp / "s.log").write_text("new")
        (tmp / "s.truth.json").write_text("{}")
    assert sorted(p.name for p in d.iterdir()) == ["s.log", "s.truth.json"] and (d / "s.log").read_text() == "new"
    with pytest.raises(OutputDirError, match="not one of the files"):
        with RunFiles(d / "s.log", names) as tmp:
            (tmp / "other.txt").write_text("x")
    assert sorted(p.name for p in d.iterdir()) == ["s.log", "s.truth.json"]
    with RunDir(d, force=True, command="x"):
        with pytest.raises(OutputDirError, match="another tcdiag run"):
            with RunFiles(d / "t.log", ("t.log",)):
                pass
    assert not (d / "t.log").exists()
    (d / "sub").mkdir()
    with pytest.raises(OutputDirError, match="is a folder"):
        with RunFiles(d / "sub", ("sub",)):
            pass
    assert not list(d.glob(".tcdiag-tmp-*"))

    f = tmp_path / "fleet"
    with pytest.raises(RuntimeError):
        with InPlaceDir(f, "x", "") as o:
            (o / "store" / "trips").mkdir(parents=True)
            (o / "store" / "trips" / "a.parquet").write_text("1")
            (o / "truth.json").write_text("{}")
            raise RuntimeError("the run fails")
    assert not f.exists()
    f.mkdir()
    with pytest.raises(RuntimeError):
        with InPlaceDir(f, "x", "") as o:
            (o / "truth.json").write_text("{}")
            raise RuntimeError("the run fails")
    assert f.is_dir() and not any(f.iterdir())  # an empty folder it did not make stays, empty
    with InPlaceDir(f, "x", "") as o:
        (o / "captures").mkdir()
        (o / "captures" / "c.log").write_text("1")
    assert sorted(p.relative_to(f).as_posix() for p in f.rglob("*")) == ["captures", "captures/c.log"]
    with pytest.raises(OutputDirError, match="no tcdiag run wrote"):
        with RunDir(f, command="x", expect=("captures",)):
            pass
    with pytest.raises(OutputDirError, match="is not empty"):
        with InPlaceDir(f, "x", "a new or empty folder"):
            pass


def test_force_replaces_tcdiag_files_and_keeps_the_users(tmp_path, small_log):
    o = tmp_path / "out"
    o.mkdir()
    (o / "notes.txt").write_text("mine")
    assert run_env("decode", small_log, "-o", o, "--force").returncode == 0
    first = json.loads((o / "tcdiag-run.json").read_text())
    assert set(first["files"]) == {"signals.parquet", "wide.parquet"} and first["tcdiag_manifest"] == 1
    r = run_env("decode", small_log, "-o", o, "--frames")  # a tcdiag folder now: no --force needed
    assert r.returncode == 0, r.stderr
    assert (o / "notes.txt").read_text() == "mine" and (o / "frames.parquet").exists()


def test_two_runs_into_one_folder(tmp_path, big_log):
    """The second run is refused while the first holds the folder; the first is unharmed."""
    o = tmp_path / "out"
    p = subprocess.Popen(TCDIAG + ["decode", str(big_log), "-o", str(o)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, env=_env())
    t0 = time.time()
    while not list(o.glob(".tcdiag-tmp-*")) and p.poll() is None and time.time() - t0 < 60:
        time.sleep(0.02)
    r = run_env("decode", big_log, "-o", o)
    _, err = p.communicate(timeout=300)
    assert p.returncode == 0, err
    one_line(r, 2, "another tcdiag run is writing into this folder")
    assert sorted(x.name for x in o.iterdir()) == ["signals.parquet", "tcdiag-run.json", "wide.parquet"]


# -- SIGTERM (and a parent killed outright): no child, no /dev/shm file, one line, exit 143 ---------

def _start_and_term(args, tag, min_procs, tmp_path, timeout=120):
    p = subprocess.Popen(TCDIAG + [str(a) for a in args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env=_env(tag))
    t0 = time.time()
    while len(tagged(tag)) < min_procs and p.poll() is None and time.time() - t0 < timeout:
        time.sleep(0.02)
    seen = len(tagged(tag))
    shm_seen = shm_of(p.pid)
    p.send_signal(signal.SIGTERM)
    out, err = p.communicate(timeout=120)
    return p, seen, shm_seen, out, err


def _gone(tag, pid, wait=10.0):
    t0 = time.time()
    while (tagged(tag) or shm_of(pid)) and time.time() - t0 < wait:
        time.sleep(0.05)
    return tagged(tag), shm_of(pid)


@pytest.mark.parametrize("cmd", ["decode", "analyze", "info"])
def test_sigterm_stops_the_split_readers_workers(tmp_path, big_log, cmd):
    import uuid

    tag = uuid.uuid4().hex
    o = tmp_path / "out"
    args = [cmd, big_log] + (["-o", o] if cmd != "info" else [])
    p, seen, _, out, err = _start_and_term(args, tag, 2, tmp_path)  # the command and its forked reader
    assert seen >= 2, "the reader's worker never started"
    assert p.returncode == 143, err
    assert err.strip().count("\n") == 0 and "terminated (SIGTERM)" in err and "Traceback" not in err, err
    procs, shm = _gone(tag, p.pid)
    assert procs == [] and shm == [], (procs, shm)
    assert not o.exists()  # a run stopped leaves no folder it created


def test_killed_parent_takes_its_workers_and_the_next_run_sweeps_shm(tmp_path, big_log):
    import uuid

    tag = uuid.uuid4().hex
    p = subprocess.Popen(TCDIAG + ["info", str(big_log)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=_env(tag))
    t0 = time.time()
    while len(tagged(tag)) < 2 and p.poll() is None and time.time() - t0 < 60:
        time.sleep(0.02)
    p.kill()
    p.communicate(timeout=60)
    t0 = time.time()
    while tagged(tag) and time.time() - t0 < 10:
        time.sleep(0.05)
    assert tagged(tag) == []  # PR_SET_PDEATHSIG: the worker died with its parent
    fake = Path(f"/dev/shm/tcdiag-{p.pid}-deadbeef0000")  # what a worker killed mid-write would leave
    fake.write_bytes(b"x")
    r = run_env("info", big_log, "--json")
    assert r.returncode == 0, r.stderr
    assert shm_of(p.pid) == []


def test_sigterm_stops_fleet_ingest_workers(tmp_path):
    import uuid

    src = tmp_path / "src"
    raw = lzma.decompress(BASE.read_bytes()).splitlines(keepends=True)
    for k in range(4):  # four different captures (the same content twice is analyzed once)
        d = src / "d1" / f"bus{k}"
        d.mkdir(parents=True)
        (d / "trip.log").write_bytes(b"".join(raw[: len(raw) - 1000 * k]))
    store = tmp_path / "store"
    tag = uuid.uuid4().hex
    p, seen, _, out, err = _start_and_term(["fleet", "ingest", src, "--store", store, "--workers", "2"], tag, 3, tmp_path)
    assert seen >= 3, "the pool's workers never started"
    assert p.returncode == 143, err
    assert err.strip().count("\n") == 0 and "terminated (SIGTERM)" in err and "Traceback" not in err, err
    procs, _ = _gone(tag, p.pid)
    assert procs == []
    before = snapshot(store)
    time.sleep(2.0)
    assert snapshot(store) == before  # nothing goes on writing into the store after the command has ended
    r = run_env("fleet", "ingest", src, "--store", store, "--workers", "2", "--json")  # and it resumes
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["done"] + s["skipped"] == 4 and s["failed"] == 0


# -- streams: every byte of a pipe, a FIFO, stdin ----------------------------------------------------

def test_pipes_fifos_and_stdin_read_every_byte(tmp_path, small_log):
    import os
    import threading

    text = small_log.read_bytes()
    n = text.count(b"\n")
    gz = gzip.compress(text)
    fifo = tmp_path / "cap.fifo"
    os.mkfifo(fifo)
    fifo_gz = tmp_path / "cap.log.gz"
    os.mkfifo(fifo_gz)
    cases = [  # (arguments, bytes on stdin or into the FIFO, the FIFO)
        (["info", "/dev/stdin", "--format", "candump-log", "--json"], text, None),
        (["info", "/dev/stdin", "--json"], text, None),
        (["info", "-", "--json"], text, None),
        (["info", "-", "--json"], gz, None),
        (["info", str(fifo), "--json"], text, fifo),
        (["info", str(fifo_gz), "--json"], gz, fifo_gz),
    ]
    for args, data, f in cases:
        if f is None:
            r = subprocess.run(TCDIAG + args, input=data, capture_output=True, timeout=120, env=_env())
        else:
            t = threading.Thread(target=lambda: Path(f).write_bytes(data))
            t.start()
            r = subprocess.run(TCDIAG + args, capture_output=True, timeout=120, env=_env())
            t.join(10)
        assert r.returncode == 0, (args, r.stderr)
        i = json.loads(r.stdout)
        assert i["frames"] == n and i["skipped"]["total"] == 0, (args, i["frames"], i["skipped"])
    o = tmp_path / "dec"
    r = subprocess.run(TCDIAG + ["decode", "-", "-o", str(o), "--json"], input=text, capture_output=True, timeout=120, env=_env())
    assert r.returncode == 0, r.stderr
    import hashlib

    import pyarrow.parquet as pq

    md = pq.read_schema(o / "signals.parquet").metadata
    assert md[b"tcdiag.capture_sha256"].decode() == hashlib.sha256(text).hexdigest()  # the bytes that came through the pipe
    assert json.loads(r.stdout)["frames"] == n


# -- bombs: linear time, bounded memory, the good data around them kept -------------------------------

def _peak_rss_mb(args) -> tuple[subprocess.CompletedProcess, float]:
    """Run the command in a fresh process of its own and return its peak resident memory."""
    code = ("import resource, subprocess, sys, json; r = subprocess.run(sys.argv[1:], capture_output=True, text=True); "
            "print(json.dumps([r.returncode, r.stdout, r.stderr, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss]))")
    w = subprocess.run([sys.executable, "-c", code] + TCDIAG + [str(a) for a in args], capture_output=True, text=True,
                       timeout=600, env=_env())
    rc, out, err, kb = json.loads(w.stdout)
    return subprocess.CompletedProcess(args, rc, out, err), kb / 1024


def test_bombs_are_reported_not_ground_through(tmp_path, lines):
    good = b"".join(lines[:1000])
    after = b"".join(lines[1000:1500])
    nul = bytes(1 << 24)
    # 1,000 lines, then 512 MB of NUL bytes without a newline, compressed (~0.5 MB of gzip)
    gzb = tmp_path / "bomb.log.gz"
    with gzip.open(gzb, "wb", compresslevel=1) as f:
        f.write(good)
        for _ in range(32):
            f.write(nul)
    # plain: 1,000 lines, 48 MB without a newline, 500 more lines (the split reader's size)
    plain = tmp_path / "nul.log"
    with open(plain, "wb") as f:
        f.write(good)
        for _ in range(3):
            f.write(nul)
        f.write(b"\n" + after)
    xzb = tmp_path / "bomb.log.xz"
    with lzma.open(xzb, "wb", preset=0) as f:
        f.write(good)
        for _ in range(32):
            f.write(nul)
    # the bomb (gzip -1 of NUL bytes: 230:1, below any ratio a limit could take without refusing real
    # logs, up to 108:1) stops at 64 MiB without a newline; xz's 7,000:1 at the ratio
    scr = tmp_path / "screen.txt.gz"  # candump's screen output (read whole, not streamed): the same limit
    with gzip.open(scr, "wb", compresslevel=1) as f:
        f.write(b"".join(b"(%.6f)  can0  18F00E00   [8]  82 16 39 C4 FF FF FF FF\n" % (1.6e9 + k / 100) for k in range(1000)))
        for _ in range(32):
            f.write(nul)
    r, mb = _peak_rss_mb(["info", scr, "--json"])
    assert r.returncode == 0, r.stderr
    i = json.loads(r.stdout)
    assert i["format"] == "candump-screen" and i["frames"] == 1000 and "without a newline" in i["ended_early"], i
    assert mb < 1000, mb
    cases = [(gzb, 1000, "without a newline"), (xzb, 1000, "decompression ratio"), (plain, 1500, None)]
    for p, frames, ended in cases:
        r, mb = _peak_rss_mb(["info", p, "--json"])
        assert r.returncode == 0, r.stderr
        i = json.loads(r.stdout)
        assert i["frames"] == frames, (p.name, i["frames"])
        over = [k for k in i["skipped"]["counts"] if k.startswith("overlong line")]
        assert over and i["skipped"]["counts"][over[0]] == 1 and i["skipped"]["first_lines"][over[0]] == [1001], i["skipped"]
        if ended:
            assert ended in (i["ended_early"] or ""), i["ended_early"]
        assert mb < 1000, (p.name, mb)
    # the split reader counts the run as one process does (one line, the same line numbers)
    fr1 = read_capture(plain)
    from tcdiag.capture.candump import read_candump_log

    fr4 = read_candump_log(plain, workers=4)
    assert len(fr4) == len(fr1) == 1500 and fr4.skipped.as_dict() == fr1.skipped.as_dict()
    assert np.array_equal(fr4.timestamp_s, fr1.timestamp_s)


# -- clocks that cannot give a time axis --------------------------------------------------------------

def test_clock_without_a_time_axis(tmp_path, lines):
    a = lines[:6000]
    zero = tmp_path / "zero.log"
    zero.write_bytes(b"".join(_with_ts(x, 0.0) for x in a))
    burst = tmp_path / "burst.log"  # 6,000 frames within 1 ms
    burst.write_bytes(b"".join(_with_ts(x, 1.6e9 + k * 1e-7) for k, x in enumerate(a)))
    coarse = tmp_path / "coarse.log"  # a clock that ticks every 100 s
    coarse.write_bytes(b"".join(_with_ts(x, 1.6e9 + 100 * (k // 3000)) for k, x in enumerate(a)))
    screen = tmp_path / "screen.txt"  # candump's screen output without -t
    screen.write_text("".join(f"  can0  {x.split(b' ')[2].split(b'#')[0].decode():>8}   [8]  "
                              + " ".join("00" for _ in range(8)) + "\n" for x in a))
    for p, why in ((zero, "same timestamp"), (burst, "frames/s"), (coarse, "too coarse"), (screen, "same timestamp")):
        one_line(run_env("analyze", p, "-o", tmp_path / "o"), 2, why)
        assert not (tmp_path / "o").exists()
        r = run_env("info", p, "--json")
        assert r.returncode == 0, r.stderr
        assert why in json.loads(r.stdout)["clock_problem"]
    r = run_env("decode", zero, "-o", tmp_path / "d")
    assert r.returncode == 0 and "warning: clock:" in r.stderr and "same timestamp" in r.stderr, r.stderr
    r = run_env("info", zero)
    assert "clock: all 6,000 frames carry the same timestamp" in r.stdout


# -- numeric options ---------------------------------------------------------------------------------

def test_every_numeric_option_is_checked(tmp_path, small_log):
    o = tmp_path / "o"
    cases = [
        (["decode", small_log, "-o", o, "--rate", "0"], "--rate"), (["decode", small_log, "-o", o, "--rate", "-5"], "--rate"),
        (["decode", small_log, "-o", o, "--rate", "1e6"], "--rate"), (["decode", small_log, "-o", o, "--rate", "nan"], "--rate"),
        (["decode", small_log, "-o", o, "--staleness", "0"], "--staleness"),
        (["decode", small_log, "-o", o, "--staleness", "inf"], "--staleness"),
        (["decode", small_log, small_log, "-o", o, "--workers", "0"], "--workers"),
        (["analyze", small_log, "-o", o, "--rate", "0"], "--rate"), (["analyze", small_log, "-o", o, "--rate", "-1"], "--rate"),
        (["analyze", small_log, "-o", o, "--rate", "abc"], "--rate"),
        (["converter", "curves", "-o", o, "--speed", "-800"], "--speed"),
        (["converter", "solve", "--mode", "known-speeds", "--wi", "1e999rpm", "--wt", "1000rpm"], "--wi"),
        (["synth", "-o", tmp_path / "s.log", "--drop-rate", "1.5"], "--drop-rate"),
        (["synth", "-o", tmp_path / "s.log", "--jitter-ms", "-1"], "--jitter-ms"),
        (["synth", "-o", tmp_path / "s.log", "--na-rate", "2"], "--na-rate"),
        (["live", "-i", "virtual", "-c", "x", "--duration", "-1"], "--duration"),
        (["live", "-i", "virtual", "-c", "x", "--rate", "0"], "--rate"),
        (["replay", small_log, "-i", "virtual", "-c", "x", "--rate", "-2"], "--rate"),
        (["gap", "validate", "--cases", "0"], "--cases"), (["gap", "validate", "--noise", "-1"], "--noise"),
        (["gap", "diagnose", small_log, "--workers", "-1"], "--workers"),
        (["fleet", "ingest", small_log, "--store", tmp_path / "st", "--rate", "0"], "--rate"),
        (["fleet", "ingest", small_log, "--store", tmp_path / "st", "--workers", "0"], "--workers"),
    ]
    for args, opt in cases:
        r = run_env(*args)
        one_line(r, 2, opt)
    assert not o.exists() and not (tmp_path / "st").exists() and not (tmp_path / "s.log").exists()
    # a rate that passes the option check but makes an absurd table: refused before it is built
    from tcdiag.capture.clock import check_grid
    from tcdiag.errors import CaptureFormatError

    with pytest.raises(CaptureFormatError, match="lower rate_hz") as ei:  # the library names its keyword,
        check_grid(0.0, 36000.0, 1000.0, 40)
    from tcdiag.cli._shared import error_text

    assert error_text(ei.value).endswith("lower --rate")  # the command line its flag


# -- the system says no: permission, a full disk, a file-size limit ----------------------------------

def _unshare_ok() -> bool:
    import shutil as sh

    if not sh.which("unshare"):
        return False
    r = subprocess.run(["unshare", "-m", "sh", "-c", "mount -t tmpfs -o size=64k none /mnt && umount /mnt"],
                       capture_output=True)
    return r.returncode == 0


def test_system_errors_are_one_line(tmp_path, small_log):
    import os
    import resource

    big = tmp_path / "base.log"
    big.write_bytes(lzma.decompress(BASE.read_bytes()))  # its signals.parquet is 1.2 MB
    # EFBIG: a file-size limit of 512 KB in the command's process (Python ignores SIGXFSZ: write() fails)
    limit = lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (512 << 10, 512 << 10))  # noqa: E731
    for cmd in ("decode", "analyze"):
        o = tmp_path / f"efbig_{cmd}"
        r = run_env(cmd, big, "-o", o, preexec_fn=limit)
        one_line(r, 2, "file too large")
        assert not o.exists()
        # into a folder a run wrote before: that run's files unchanged, no temporary folder left
        assert run_env(cmd, small_log, "-o", o).returncode == 0
        before = snapshot(o)
        one_line(run_env(cmd, big, "-o", o, preexec_fn=limit), 2, "file too large")
        assert snapshot(o) == before
    # EACCES: a folder the command may not write into. Root passes every permission check, so the
    # command runs without the capabilities that let it (CAP_DAC_OVERRIDE, CAP_DAC_READ_SEARCH
    # dropped from its bounding set before exec): the permission bits apply as to any user
    def no_override():
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        for cap in (1, 2):
            libc.prctl(24, cap, 0, 0, 0)  # PR_CAPBSET_DROP
    ro = tmp_path / "ro"
    ro.mkdir()
    (ro / "kept").mkdir()
    os.chmod(ro, 0o555)
    try:
        probe = run_env("decode", small_log, "-o", ro / "x", preexec_fn=no_override)
        if probe.returncode == 0:
            pytest.fail("the permission bits did not apply: " + probe.stderr)
        for args in (["decode", small_log, "-o", ro / "new"], ["analyze", small_log, "-o", ro / "new"],
                     ["decode", small_log, small_log, "-o", ro / "b"], ["decode", small_log, "-o", ro, "--force"],
                     ["converter", "curves", "-o", ro / "c"]):
            r = run_env(*args, preexec_fn=no_override)
            one_line(r, 2, "permission denied")
        assert sorted(p.name for p in ro.iterdir()) == ["kept"]
    finally:
        os.chmod(ro, 0o755)
    # ENOSPC: a real full disk, a 256 KB tmpfs mounted in a mount namespace of the command's own
    if not _unshare_ok():
        pytest.skip("no mount namespace here (unshare -m): ENOSPC not exercised")
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    script = (f"mount -t tmpfs -o size=256k none {mnt} || exit 99; "
              f"{' '.join(TCDIAG)} decode {small_log} -o {mnt}/out >/dev/null 2>&1 || exit 98; "
              f"sha256sum {mnt}/out/* > {tmp_path}/before.txt; "
              f"{' '.join(TCDIAG)} decode {big} -o {mnt}/out 2> {tmp_path}/err.txt; echo $? > {tmp_path}/rc.txt; "
              f"{' '.join(TCDIAG)} analyze {big} -o {mnt}/new 2> {tmp_path}/err2.txt; echo $? > {tmp_path}/rc2.txt; "
              f"sha256sum {mnt}/out/* > {tmp_path}/after.txt; ls -A {mnt} > {tmp_path}/ls.txt; ls -A {mnt}/out > {tmp_path}/ls2.txt")
    w = subprocess.run(["unshare", "-m", "sh", "-c", script], capture_output=True, text=True, timeout=600, env=_env())
    assert w.returncode == 0, (w.returncode, w.stderr)
    for rc, err in (("rc.txt", "err.txt"), ("rc2.txt", "err2.txt")):
        r = subprocess.CompletedProcess([], int((tmp_path / rc).read_text()), "", (tmp_path / err).read_text())
        one_line(r, 2, "no space left on the device")
    assert (tmp_path / "before.txt").read_text() == (tmp_path / "after.txt").read_text()
    assert (tmp_path / "ls.txt").read_text().split() == ["out"]  # no folder of the failed analyze, no temporary folder
    assert sorted((tmp_path / "ls2.txt").read_text().split()) == ["signals.parquet", "tcdiag-run.json", "wide.parquet"]


def test_batches_with_failures_exit_1_and_say_how_many(tmp_path, small_log):
    import resource

    junk = tmp_path / "junk.log"
    junk.write_bytes(np.random.default_rng(1).bytes(30000))
    o = tmp_path / "o"
    r = run_env("decode", small_log, junk, "-o", o)
    one_line(r, 1, "1 of 2 captures failed")
    b = json.loads((o / "batch.json").read_text())
    assert b["ok"] == 1 and b["failed"] == 1
    # fleet ingest: every capture fails to be written (a file-size limit), the failures are recorded, exit 1
    src = tmp_path / "src" / "d1" / "bus1"
    src.mkdir(parents=True)
    (src / "trip.log").write_bytes(lzma.decompress(BASE.read_bytes()))
    limit = lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (200 << 10, 200 << 10))  # noqa: E731
    r = run_env("fleet", "ingest", tmp_path / "src", "--store", tmp_path / "store", "--workers", "1", preexec_fn=limit)
    assert r.returncode == 1, r.stderr
    assert "Traceback" not in r.stderr and "1 of 1 captures failed" in r.stderr, r.stderr
