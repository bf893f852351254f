"""What the README promises of the tests that need real peers (Chromium, the vcan VM's packages):
on a machine without them they skip and say which is missing; under ``CI=true`` they fail instead.

Each case runs pytest on the peer tests in a child whose PATH holds only a directory with the
interpreter in it, so no peer program can be found whatever this machine has installed.
"""

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PEER_TESTS = ["tests/test_analysis.py::test_report_renders_in_headless_chromium",
              "tests/test_vcan_vm.py::test_live_on_a_real_vcan_in_a_vm"]


def _run(tmp_path, ci: str):
    bare = tmp_path / "bin"
    bare.mkdir(exist_ok=True)
    if not (bare / "python").exists():
        (bare / "python").symlink_to(sys.executable)
    env = {k: v for k, v in os.environ.items() if k not in ("CI",)}
    env["PATH"] = str(bare)
    env["CI"] = ci
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO), env.get("PYTHONPATH", "")) if p)
    return subprocess.run([sys.executable, "-m", "pytest", "-rs", "-p", "no:cacheprovider", *PEER_TESTS],
                          cwd=REPO, env=env, capture_output=True, text=True, timeout=600)


@pytest.mark.parametrize("ci", ["false", "true"])
def test_peer_tests_without_their_peers(tmp_path, ci):
    r = _run(tmp_path, ci)
    out = r.stdout + r.stderr
    assert "Traceback" not in out and "TypeError" not in out, out[-3000:]
    if ci == "false":
        # a developer's machine: both skip, each naming what is missing, and the run is green
        assert r.returncode == 0, out[-3000:]
        assert "2 skipped" in out, out[-3000:]
        assert "no chromium on this machine" in out, out[-3000:]
        assert "needs " in out and "qemu-system-x86" in out, out[-3000:]
    else:
        # CI: a missing peer is a failure that says which peer, never a silent skip
        assert r.returncode == 1, out[-3000:]
        assert "2 failed" in out or "2 errors" in out, out[-3000:]
        assert out.count("a peer this test needs is missing") >= 2, out[-3000:]
