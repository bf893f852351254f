"""What `pip install` gives: the built wheel carries every data file the package opens at run time."""

import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory):
    out = tmp_path_factory.mktemp("dist")
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", str(ROOT), "-w", str(out)],
                       capture_output=True, text=True)
    if r.returncode != 0:
        pytest.fail(f"pip wheel failed:\n{r.stdout}\n{r.stderr}")
    return next(out.glob("tcdiag-*.whl"))


def test_wheel_has_every_data_file(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    data = ROOT / "tcdiag" / "data"
    tree = {("tcdiag/data/" + str(p.relative_to(data))) for p in data.rglob("*")
            if p.is_file() and "__pycache__" not in p.parts and p.suffix != ".pyc"}
    missing = sorted(tree - names)
    assert not missing, f"files under tcdiag/data missing from the wheel: {missing}"
    # the demo's sample and the default presets the commands open without arguments
    for must in ("tcdiag/data/samples/wvu_suburban_overrun_braking.log.xz", "tcdiag/data/vehicles/ic_bus_phev.toml",
                 "tcdiag/data/geometry/allison_tc210.toml", "tcdiag/data/dbc/j1939_bus.dbc", "tcdiag/data/cycles/wvu_suburban.csv"):
        assert must in names


def test_wheel_has_every_module(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    mods = {str(p.relative_to(ROOT)) for p in (ROOT / "tcdiag").rglob("*.py") if "__pycache__" not in p.parts}
    assert not sorted(mods - names)


def test_no_artefacts_committed():
    files = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True).stdout.split()
    if not files:
        pytest.skip("git ls-files lists nothing: not a git checkout (an sdist or a copy), no committed files to check")
    bad = [f for f in files if f.endswith((".whl", ".pyc", ".egg")) or "/__pycache__/" in f]
    assert not bad, f"build artefacts committed: {bad}"
