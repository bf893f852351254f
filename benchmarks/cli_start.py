"""How fast `tcdiag --help` starts, as a process, against the CLI framework it runs on.

Run: ``python benchmarks/cli_start.py [--runs 31]``

Times, alternating run by run (so the machine's load falls on both alike), with the interpreter
start and every import included:

* ``python -m tcdiag --help`` (the command's own start: its CLI modules, typer, rich, malloc tuning),
* the baseline: ``python -c "import typer, rich.console"``, the framework alone, which no tcdiag
  change can make faster.

Printed: the median wall and CPU seconds of each and the ratio to the baseline. The commands' work
(reading, decoding) is not in it: see cli_throughput.py. Run from a folder without a ``tcdiag/``
package in it (``python -m`` puts the working folder first on the path); this script runs them in
a temporary folder, with the tcdiag of this script's tree (or ``--tree``'s).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from cli_throughput import _run, median  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=31)
    ap.add_argument("--tree", type=Path, default=HERE.parent, help="the checkout whose tcdiag is timed (default: this one)")
    a = ap.parse_args()
    env = dict(os.environ, PYTHONPATH=str(a.tree.resolve()))
    help_cmd = [sys.executable, "-m", "tcdiag", "--help"]
    base_cmd = [sys.executable, "-c", "import typer, rich.console"]
    with tempfile.TemporaryDirectory() as tmp:
        cwd = os.getcwd()
        os.chdir(tmp)
        try:
            r = subprocess.run(help_cmd, env=env, capture_output=True, text=True)
            if r.returncode != 0 or "Usage" not in r.stdout:
                raise SystemExit(f"tcdiag --help failed:\n{r.stderr[-2000:]}")
            os.environ["PYTHONPATH"] = env["PYTHONPATH"]
            walls = {"help": [], "base": []}
            cpus = {"help": [], "base": []}
            for i in range(a.runs):
                order = (("help", help_cmd), ("base", base_cmd)) if i % 2 == 0 else (("base", base_cmd), ("help", help_cmd))
                for k, cmd in order:
                    walls[k].append(_run(cmd, cpus[k]))
        finally:
            os.chdir(cwd)
    hw, bw, hc, bc = median(walls["help"]), median(walls["base"]), median(cpus["help"]), median(cpus["base"])
    print(f"{a.runs} runs each, alternating")
    print(f"baseline  python -c 'import typer, rich.console'  {bw:.3f} s wall  {bc:.3f} s CPU")
    print(f"tcdiag --help                                    {hw:.3f} s wall  {hc:.3f} s CPU   "
          f"{hw / bw:.2f}x the baseline (wall), {hc / bc:.2f}x (CPU)")


if __name__ == "__main__":
    main()
