"""`tcdiag demo`: the main job on the bundled sample capture."""

from __future__ import annotations

import sys
from pathlib import Path

import typer

from ..errors import TcdiagError
from ._shared import _fail, _fail_write, _interrupted, app, out


@app.command()
def demo(
    out_dir: Path = typer.Option(Path("demo-output"), "-o", "--out", help="output folder"),
    force: bool = typer.Option(False, "--force", help="write into a non-empty folder no tcdiag run wrote"),
):
    """Run the main job on the bundled sample capture and write its outputs.

    [bold]Example[/]

      tcdiag demo --out demo-output
    """
    from ..demo import run_demo
    from ..outdir import RunDir

    class _Final:  # what the demo prints names the output folder, not its temporary one
        def print(self, *a, **k):
            out.print(*(x.replace(str(tmp), str(out_dir)) if isinstance(x, str) else x for x in a), **k)

    try:
        with RunDir(out_dir, force, "tcdiag demo " + " ".join(sys.argv[2:]), expect=("info.json",)) as tmp:
            run_demo(tmp, console=_Final())
    except TcdiagError as e:
        _fail(e)
    except OSError as e:
        _fail_write(e, out_dir)
    except KeyboardInterrupt:
        _interrupted(out_dir)
