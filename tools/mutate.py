"""`make mutate`: plant each bug of tools/mutants.toml in a copy of the tree, run the tests named for
it, and report which bugs the tests kill and which survive.

A mutant is a small plausible bug in the science (a boundary moved by one, a sign flipped, a unit
confused), written down as an exact snippet of a source file and its replacement. The list is kept
in the repository and grows with the code; a snippet that no longer occurs in its file is *stale*
and reported as such (the list must follow the code, not silently stop testing it).

How a mutant is run:

1. the working tree's files (``git ls-files -co --exclude-standard``: tracked and new, not ignored)
   are copied once to a temporary folder; nothing in the checkout is ever modified;
2. every distinct set of test files is first run on the unmutated copy (the baseline): a test set
   that fails there cannot kill anything, and its mutants are reported as ``invalid``;
3. the mutant's file is rewritten with the snippet replaced, its tests are run (``pytest -x``, no
   byte-code written, a fresh compiled-DBC cache, ``CI`` unset so a missing peer skips rather than
   fails) and the file is restored. Failing tests: *killed*; passing: *survived*; a run past the
   time-out: killed (time-out), as mutation tools count it.

The exit status is 0 when every mutant run was killed, 1 when one survived, 2 for a stale or
invalid mutant or a list error.

    python tools/mutate.py                     # every mutant of the list
    python tools/mutate.py --class clock live  # some classes
    python tools/mutate.py --id units.grade-in-degrees
    python tools/mutate.py --check             # only check that every snippet still applies
    python tools/mutate.py --json mutate.json  # the results as JSON too
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LIST = ROOT / "tools" / "mutants.toml"
FIELDS = {"id", "class", "file", "original", "mutated", "tests", "why", "count"}


@dataclass
class Mutant:
    id: str
    klass: str
    file: str
    original: str
    mutated: str
    tests: list
    why: str
    count: int = 1  # occurrences of the snippet in the file; every one is replaced
    result: str = ""
    seconds: float = 0.0
    detail: str = ""
    extra: dict = field(default_factory=dict)


def load(path: Path = LIST) -> tuple[list[Mutant], dict]:
    """The mutants of the list and its [classes] table (class -> what it covers)."""
    raw = tomllib.loads(path.read_text())
    classes = raw.get("classes", {})
    out, seen = [], set()
    for i, m in enumerate(raw.get("mutant", [])):
        unknown = set(m) - FIELDS
        missing = {"id", "class", "file", "original", "mutated", "tests"} - set(m)
        if unknown or missing:
            raise SystemExit(f"{path.name}: mutant #{i + 1} ({m.get('id', '?')}): "
                             f"{'unknown fields ' + ', '.join(sorted(unknown)) if unknown else ''}"
                             f"{'missing fields ' + ', '.join(sorted(missing)) if missing else ''}")
        if m["id"] in seen:
            raise SystemExit(f"{path.name}: mutant id {m['id']!r} appears twice")
        if m["class"] not in classes:
            raise SystemExit(f"{path.name}: mutant {m['id']!r}: class {m['class']!r} is not in [classes]")
        if m["original"] == m["mutated"]:
            raise SystemExit(f"{path.name}: mutant {m['id']!r}: the mutated snippet equals the original")
        seen.add(m["id"])
        out.append(Mutant(m["id"], m["class"], m["file"], m["original"], m["mutated"], list(m["tests"]),
                          m.get("why", ""), int(m.get("count", 1))))
    return out, classes


def stale(m: Mutant, root: Path = ROOT) -> str:
    """Why the mutant no longer applies to the tree ('' when it does)."""
    p = root / m.file
    if not p.exists():
        return f"{m.file} does not exist"
    n = p.read_text().count(m.original)
    if n != m.count:
        return f"the snippet occurs {n} time(s) in {m.file}, the list says {m.count}"
    for t in m.tests:
        if not (root / t.split("::")[0]).exists():
            return f"test file {t} does not exist"
    return ""


def _tree_files(root: Path) -> list[str]:
    r = subprocess.run(["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=root, capture_output=True)
    if r.returncode != 0:
        raise SystemExit("mutate: not a git checkout (the tree to copy is what git ls-files lists)")
    return [f for f in r.stdout.decode().split("\0") if f and (root / f).is_file()]


def copy_tree(root: Path, dest: Path) -> None:
    for f in _tree_files(root):
        d = dest / f
        d.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(root / f, d)


def run_tests(tree: Path, tests: list, timeout: float, cache: Path) -> tuple[str, float, str]:
    """(outcome, seconds, last line): outcome 'pass', 'fail', 'timeout' or 'error'."""
    env = dict(os.environ)
    env.pop("CI", None)  # a missing peer skips (and the baseline says so), never "kills" a mutant
    env.update(PYTHONPATH=str(tree), PYTHONDONTWRITEBYTECODE="1", TCDIAG_CACHE_DIR=str(cache),
               PYTHONHASHSEED="0")
    shutil.rmtree(cache, ignore_errors=True)
    cmd = [sys.executable, "-m", "pytest", "-x", "-p", "no:cacheprovider", "--no-header", "-rfE", *tests]
    t0 = time.perf_counter()
    try:
        r = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return "timeout", time.perf_counter() - t0, f"no result after {timeout:.0f} s"
    dt = time.perf_counter() - t0
    lines = [ln for ln in (r.stdout + r.stderr).strip().splitlines() if ln.strip()]
    last = lines[-1] if lines else ""
    if r.returncode == 0:
        return "pass", dt, last
    if r.returncode == 1:
        first = next((ln for ln in lines if ln.startswith(("FAILED", "ERROR"))), last)
        return "fail", dt, first
    return "error", dt, f"pytest exit {r.returncode}: {last}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog="\n\n".join(__doc__.split("\n\n")[-1:]))
    ap.add_argument("--list", type=Path, default=LIST, help="the mutant list (TOML)")
    ap.add_argument("--class", dest="classes", nargs="+", help="only these classes")
    ap.add_argument("--id", dest="ids", nargs="+", help="only these mutants")
    ap.add_argument("--check", action="store_true", help="only check that every snippet applies; run nothing")
    ap.add_argument("--timeout", type=float, default=900.0, help="seconds per test run (default 900)")
    ap.add_argument("--json", type=Path, help="also write the results here")
    a = ap.parse_args(argv)
    mutants, classes = load(a.list)
    if a.classes:
        bad = set(a.classes) - set(classes)
        if bad:
            raise SystemExit(f"mutate: no class {', '.join(sorted(bad))}; the list has {', '.join(classes)}")
        mutants = [m for m in mutants if m.klass in a.classes]
    if a.ids:
        bad = set(a.ids) - {m.id for m in mutants}
        if bad:
            raise SystemExit(f"mutate: no mutant {', '.join(sorted(bad))}")
        mutants = [m for m in mutants if m.id in a.ids]
    problems = [(m, stale(m)) for m in mutants]
    for m, why in problems:
        if why:
            m.result, m.detail = "stale", why
            print(f"stale    {m.id}: {why}")
    if a.check:
        print(f"mutate --check: {len(mutants)} mutants, {sum(1 for _, w in problems if w)} stale")
        return 2 if any(w for _, w in problems) else 0
    t_all = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="tcdiag-mutate-") as tmp:
        tree = Path(tmp) / "tree"
        copy_tree(ROOT, tree)
        cache = Path(tmp) / "dbc-cache"
        baseline: dict = {}
        todo = [m for m in mutants if not m.result]
        for m in todo:
            key = tuple(m.tests)
            if key not in baseline:
                out, dt, last = run_tests(tree, m.tests, a.timeout, cache)
                baseline[key] = (out, dt, last)
                print(f"baseline {'ok' if out == 'pass' else out.upper():7s} {dt:6.1f} s  {' '.join(m.tests)}  ({last})", flush=True)
            if baseline[key][0] != "pass":
                m.result, m.detail = "invalid", f"the tests fail unmutated: {baseline[key][2]}"
                print(f"invalid  {m.id}: {m.detail}", flush=True)
                continue
            p = tree / m.file
            pristine = p.read_text()
            p.write_text(pristine.replace(m.original, m.mutated))
            try:
                out, dt, last = run_tests(tree, m.tests, a.timeout, cache)
            finally:
                p.write_text(pristine)
            m.seconds = dt
            m.result = {"fail": "killed", "timeout": "killed", "pass": "survived"}.get(out, "error")
            m.detail = last if out != "timeout" else "time-out: " + last
            print(f"{m.result:8s} {dt:6.1f} s  [{m.klass}] {m.id}  ({m.detail})", flush=True)
    wall = time.perf_counter() - t_all
    summary = {}
    for k in classes:
        ms = [m for m in mutants if m.klass == k]
        if not ms:
            continue
        summary[k] = {"mutants": len(ms), "killed": sum(m.result == "killed" for m in ms),
                      "survived": [m.id for m in ms if m.result == "survived"],
                      "other": {m.id: m.result for m in ms if m.result not in ("killed", "survived")},
                      "seconds": round(sum(m.seconds for m in ms), 1)}
    print("\nclass        killed/total   seconds")
    for k, s in summary.items():
        print(f"{k:12s} {s['killed']:>6d}/{s['mutants']:<6d} {s['seconds']:8.1f}"
              + (f"   survived: {', '.join(s['survived'])}" if s["survived"] else "")
              + (f"   {', '.join(f'{i}: {r}' for i, r in s['other'].items())}" if s["other"] else ""))
    n_k = sum(s["killed"] for s in summary.values())
    n = sum(s["mutants"] for s in summary.values())
    print(f"{'total':12s} {n_k:>6d}/{n:<6d} {wall:8.1f} s wall (baselines included)")
    if a.json:
        a.json.write_text(json.dumps({"summary": summary, "wall_s": round(wall, 1), "python": sys.version.split()[0],
                                      "mutants": [{"id": m.id, "class": m.klass, "result": m.result,
                                                   "seconds": round(m.seconds, 2), "detail": m.detail} for m in mutants]},
                                     indent=2))
    if any(m.result in ("stale", "invalid", "error") for m in mutants):
        return 2
    return 1 if any(m.result == "survived" for m in mutants) else 0


if __name__ == "__main__":
    sys.exit(main())
