"""The tcdiag command line: a thin shell, every command argument parsing around one library or job call.

One module per command group, each registering its commands on the one typer app of ``_shared``
(which also holds the consoles, the one-line errors and exit statuses, the interrupt handling and
the checked numeric options):

    converter.py   converter solve, converter curves        (converter.tables, jobs/converter.py)
    decode.py      decode, info                             (jobs/decode.py, batch.py)
    demo.py        demo                                     (demo.py)
    analyze.py     analyze                                  (jobs/analyze.py, batch.py)
    simulate.py    simulate, synth                          (vehicle, jobs/simulate.py, synth)
    live.py        live, replay                             (live.py)
    gap.py         gap diagnose, gap validate               (gap, jobs/gap.py)
    fleet.py       fleet ingest, report, status, demo       (fleet)

The modules are imported in this order, which is the order ``tcdiag --help`` lists the commands in.
Every import of a domain package stays inside the command function: ``tcdiag --help`` loads typer
and rich only. Every folder a command writes goes through :mod:`tcdiag.outdir`.
"""

from __future__ import annotations

import os
import sys

import typer
from rich.markup import escape

from ..errors import TcdiagError
# isort: off  (the order the commands are registered in, and listed by --help)
from . import converter, decode, demo, analyze, simulate, live, gap, fleet  # noqa: F401
# isort: on
from ._shared import _SAID, _stop_word, app, console, error_text, install_signal_handlers, os_error_line
from .live import _dashboard  # noqa: F401  (tests draw the dashboard)

__all__ = ["app", "main", "run"]


def main():
    """The console entry point: typer's app; an interrupt outside a command's own handling is one line."""
    from .. import _tuning

    _tuning.FAST_CLI = True  # this process is the command's own: see decode.dbc._import_cantools
    _tuning.single_thread_blas()  # before numpy loads (tune_malloc imports it)
    _tuning.tune_gc()  # before tune_malloc imports numpy
    _tuning.tune_malloc()  # the command's own process (never a library caller's): see tcdiag._tuning
    install_signal_handlers()
    try:
        _run_app()
    finally:
        # the command has finished (its outputs moved in, or its error said): an interrupt during the
        # interpreter's exit (joining threads, closing the worker pool) can no longer change the result
        import signal

        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
            signal.signal(sig, signal.SIG_IGN)


def _run_app() -> None:
    """typer's app in non-standalone mode: every way a command ends becomes one line and a status."""
    cx = sys.modules[typer.BadParameter.__module__]  # the click typer runs on (its own copy since typer 0.22)
    try:
        rc = app(standalone_mode=False)
    except cx.NoArgsIsHelpError as e:  # `tcdiag` alone: its help (printed already)
        sys.exit(e.exit_code)
    except cx.ClickException as e:  # a usage error: one line, like every other error
        ctx = getattr(e, "ctx", None)
        hint = f" (see {ctx.command_path} --help)" if ctx is not None else ""
        console.print("[bold red]error:[/] " + escape(" ".join(e.format_message().split())) + escape(hint))
        sys.exit(e.exit_code)
    except typer.Abort:
        word, code = _stop_word()
        console.print(f"[yellow]{word}[/]")
        sys.exit(code)
    except TcdiagError as e:
        console.print(f"[bold red]error:[/] {escape(error_text(e))}")
        sys.exit(2)
    except KeyboardInterrupt:
        word, code = _stop_word()
        console.print(f"[yellow]{word}[/]")
        sys.exit(code)
    except OSError as e:  # the system refused: permission, a full disk, a file-size limit, ...
        console.print(f"[bold red]error:[/] {escape(os_error_line(e))}")
        sys.exit(2)
    except MemoryError:
        console.print("[bold red]error:[/] out of memory (a smaller capture, a lower --rate, or more memory)")
        sys.exit(2)
    # typer turns an interrupt inside a command into exit status 130 without a word: say it once
    if rc == 130 and not _SAID["interrupted"]:
        word, rc = _stop_word()
        console.print(f"[yellow]{word}[/]")
    sys.exit(rc if isinstance(rc, int) else 0)


_EXIT = {"code": 0}


def run():
    """The ``tcdiag`` console script: :func:`main`, then the process ends without the interpreter's
    teardown. After the threads are joined and every atexit handler has run (the worker pool shut
    down), stdout and stderr are flushed and the process leaves with the command's status: freeing
    a decode's gigabyte of arrays object by object and clearing every module cost 0.04-0.06 s of
    each 4M-frame run. Every output is complete by then: files are closed and moved in by the
    command itself (tcdiag.outdir.RunDir)."""
    import atexit

    atexit.register(_leave)  # registered first: runs last
    try:
        main()
    except SystemExit as e:
        _EXIT["code"] = e.code
        raise
    except KeyboardInterrupt:
        _EXIT["code"] = 130
        raise
    except BaseException:  # the interpreter prints the traceback before the atexit handlers run
        _EXIT["code"] = 1
        raise


def _leave() -> None:
    code = _EXIT["code"]
    try:
        sys.stdout.flush()
        sys.stderr.flush()
    except Exception:
        return  # a closed or broken stream: let the interpreter finish as usual
    if code is None:
        code = 0
    elif not isinstance(code, int):
        return  # sys.exit("message"): the interpreter prints it
    os._exit(code)
