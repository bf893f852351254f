"""What every command of the tcdiag command line shares: the typer app, the two consoles, the one-line
errors and their exit statuses, how domain messages' options are spelled (:data:`FLAGS`), the
interrupt handling, the checked numeric options and the table of a batch (``decode DIR``,
``analyze DIR``). The commands themselves are in this package's other modules, one per command
group (tcdiag/cli/__init__.py)."""

from __future__ import annotations

import json
import math
import re
import sys
from pathlib import Path

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from .. import __version__
from ..errors import TcdiagError

app = typer.Typer(
    name="tcdiag",
    help="CAN captures of hybrid school buses turned into torque-converter and engine-braking diagnoses.",
    no_args_is_help=True,
    rich_markup_mode="rich",
    pretty_exceptions_enable=False,
)

# to a terminal, its own width; to a pipe or a file, whole values: rich would size tables to 80
# columns and cut a capture's path to "/home/…/fl…"
_WIDE = 4096
console = Console(stderr=True, soft_wrap=True, width=None if sys.stderr.isatty() else _WIDE)
out = Console(soft_wrap=True, width=None if sys.stdout.isatty() else _WIDE)  # one line per line, never wrapped


# the flags of the options domain messages name (tcdiag.errors.option): the one place they are spelled
FLAGS = {"fmt": "--format", "strict": "--strict", "rate_hz": "--rate", "dbc": "--dbc",
         "omega_i": "--wi", "omega_t": "--wt", "tau_i": "--ti", "tau_t": "--tt", "holdout": "--holdout", "metric": "--metric"}


def error_text(e: BaseException) -> str:
    """An error's message as the command line says it: the options it names as flags."""
    return e.text(FLAGS) if isinstance(e, TcdiagError) else str(e)


def _fail_write(e: OSError, out_dir) -> None:
    """An OSError while a command wrote into ``-o DIR``: one line that names the folder."""
    line = os_error_line(e)
    if not e.filename or ".tcdiag-tmp-" in str(e.filename):
        line = line.split(";")[0] + f" (writing into {out_dir}; nothing of this run was kept there, what an earlier run left is unchanged)"
    console.print(f"[bold red]error:[/] {escape(line)}")
    raise typer.Exit(2)


def _fail(e: Exception) -> None:
    console.print(f"[bold red]error:[/] {escape(os_error_line(e) if isinstance(e, OSError) else error_text(e))}")
    raise typer.Exit(2)


def os_error_line(e: OSError) -> str:
    """An OSError as one line: what the system said, about which file (a path inside an output
    folder's temporary folder named by the output folder)."""
    import errno

    text = str(e).splitlines()[0] if str(e) else type(e).__name__
    num = e.errno
    if num is None:  # pyarrow: "Error writing bytes to file. Detail: [errno 28] No space left on device"
        m = re.search(r"\[errno (\d+)\]", str(e), re.I)
        num = int(m.group(1)) if m else None
    what = {errno.ENOSPC: "no space left on the device", errno.EFBIG: "file too large (a file-size limit: ulimit -f)",
            errno.EACCES: "permission denied", errno.EROFS: "read-only file system", errno.EDQUOT: "disk quota exceeded",
            errno.EPERM: "operation not permitted"}.get(num, e.strerror or text)
    fn = str(e.filename or "")
    staged = ".tcdiag-tmp-" in fn
    if staged:
        fn = re.sub(r"/\.tcdiag-tmp-[^/]+", "", fn)
    return what + (f": {fn}" if fn else "") + ("; nothing of this run was kept in its output folder" if staged else "")


_SAID = {"interrupted": False, "signal": None}


class Terminated(KeyboardInterrupt):
    """SIGTERM or SIGHUP, raised in the main thread like Ctrl-C's KeyboardInterrupt, so that every
    command stops the same way: children stopped, shared memory and temporary folders removed."""


def _on_signal(signum, frame):
    import signal

    from .._procs import HOLD

    if HOLD["depth"]:  # processes being started or files moved in: raised when that is done (tcdiag._procs.held)
        HOLD["pending"] = HOLD["pending"] or signum
        return
    if signum == signal.SIGINT:
        raise KeyboardInterrupt
    if _SAID["signal"] is not None:
        return  # once: the clean-up the first one started runs undisturbed
    _SAID["signal"] = signum
    raise Terminated(signum)


def install_signal_handlers() -> None:
    """SIGTERM (what timeout, systemd and docker send) and SIGHUP (the terminal closed) handled as
    Ctrl-C is: see :class:`Terminated`. Exit status 128 + the signal's number. Any of them, Ctrl-C
    too, waits while processes are being started or outputs moved in (tcdiag._procs.held)."""
    import signal

    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, _on_signal)


def _stop_word() -> tuple[str, int]:
    """("interrupted", 130) for Ctrl-C, ("terminated (SIGTERM)", 143) for SIGTERM, ..."""
    import signal

    num = _SAID["signal"]
    if num is None:
        return "interrupted", 130
    return f"terminated ({signal.Signals(num).name})", 128 + num


def _interrupted(out_dir=None, what: str | None = None) -> None:
    """Say in one line what an interrupt (Ctrl-C, SIGTERM) left, and exit with 130 (143 for SIGTERM)."""
    from ..outdir import COMMITTED

    if what is None and out_dir is not None and str(out_dir) in COMMITTED:  # it came while the outputs moved in
        what = f"after the run had completed: its outputs are in {out_dir}"
    elif what is None and out_dir is not None:
        what = f"nothing of this run was written to {out_dir}; what an earlier run left there is unchanged"
    word, code = _stop_word()
    console.print(f"[yellow]{word}[/]" + (f": {what}" if what else ""))
    _SAID["interrupted"] = True
    raise typer.Exit(code)


def _version(value: bool) -> None:
    if value:
        out.print(f"tcdiag {__version__}")
        raise typer.Exit()


@app.callback()
def _main(version: bool = typer.Option(False, "--version", is_eager=True, callback=_version,
                                       help="Print the version and exit.")):
    """CAN captures of hybrid school buses turned into torque-converter and engine-braking diagnoses."""


# -- numeric options: every one checked before a command starts ---------------------------

def _num(lo=None, hi=None, above=None, below=None, what=""):
    """A typer callback: the value (or each of a list) finite and within the bounds; a usage error
    (one line, exit 2) otherwise."""
    rule = " and ".join(x for x in (
        f"above {above:g}" if above is not None else "", f"at least {lo:g}" if lo is not None else "",
        f"below {below:g}" if below is not None else "", f"at most {hi:g}" if hi is not None else "") if x)

    def check(value):
        for v in (value if isinstance(value, (list, tuple)) else [value]):
            if v is None:
                continue
            if not math.isfinite(v) or (above is not None and v <= above) or (lo is not None and v < lo) \
                    or (below is not None and v >= below) or (hi is not None and v > hi):
                raise typer.BadParameter(f"{v:g}: give a number {rule}{what}")
        return value

    return check


RATE_HZ = _num(above=0, hi=1000, what=" Hz")
WORKERS = _num(lo=1, hi=256)


def _run_batch(kind, captures, out_dir, kw, force, workers, as_json):
    from ..batch import expand, run_many

    files = expand(captures)
    if not files:
        _fail(TcdiagError(f"no captures in {', '.join(map(str, captures))}"))
    missing = [f for f in files if not f.exists()]
    if missing:
        _fail(TcdiagError(f"capture not found: {missing[0]}"))
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    try:
        with Progress(TextColumn(f"{kind} {{task.description}}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                      console=console, transient=True) as prog:
            task = prog.add_task("", total=len(files))
            s = run_many(kind, files, out_dir, kw, force=force, workers=workers, command=f"tcdiag {kind} " + " ".join(sys.argv[2:]),
                         on_result=lambda r: prog.advance(task), flags=FLAGS)
    except (TcdiagError, OSError) as e:
        _fail(e)
    except KeyboardInterrupt:
        _interrupted(what=f"the captures finished before it are in {out_dir}, each in its own folder; {out_dir}/batch.json "
                          "is not written")
    if as_json:
        out.print_json(json.dumps(s, default=float))
    else:
        t = Table(title=f"{s['ok']} of {s['captures']} captures ({s['workers']} process{'es' if s['workers'] > 1 else ''})")
        cols = (("capture", "out"), ("converter loss (Wh)", "engine braking (Wh)", "kWh/mi")) if kind == "analyze" else \
            (("capture", "out"), ("frames", "signals", "skipped"))
        for c in cols[0] + cols[1]:
            t.add_column(c)
        for r in s["results"]:
            if not r["ok"]:
                t.add_row(r["capture"], f"[red]{r['error']}[/]", *[""] * len(cols[1]))
            elif kind == "analyze":
                f = lambda x, d=0: "—" if x is None else f"{x:,.{d}f}"  # noqa: E731
                t.add_row(r["capture"], r["out"], f(r["converter_loss_wh"]), f(r["engine_braking_wh"]), f(r["kwh_per_mile"], 2))
            else:
                t.add_row(r["capture"], r["out"], f"{r['frames']:,}", str(r["signals"]), str(r["skipped"]))
        out.print(t)
        out.print(f"  wrote {Path(out_dir) / 'batch.json'}")
    if s["failed"]:
        console.print(f"[bold red]error:[/] {s['failed']} of {s['captures']} captures failed "
                      f"(each one's error in {escape(str(Path(out_dir) / 'batch.json'))}); the others are done")
        raise typer.Exit(1)
