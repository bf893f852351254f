"""Many captures in one call: `tcdiag analyze A B C -o DIR` / `tcdiag decode DIR/ -o OUT`.

A fleet's day is thousands of small captures; a process per capture pays the start-up (imports,
DBC parsing) each time. Here one process — or a pool of them, one per core, when there are enough
captures to pay for the workers' own start-up — takes them all. Each capture gets its own output
folder ``DIR/<name>/`` written as a single run writes it (temporary folder, moved in when complete,
manifest), and ``DIR/batch.json`` lists what each capture gave or why it failed; one failure does
not stop the others.
"""

from __future__ import annotations

import json
import re
from collections import Counter
from pathlib import Path

POOL_FROM = 8  # captures from which a pool pays for its workers' start-up (measured: benchmarks/many_files.py)


def expand(paths) -> list[Path]:
    """Files as given; folders searched recursively for capture names (sorted)."""
    from .capture.formats import is_capture_name

    out: list[Path] = []
    for p in paths:
        p = Path(p)
        if p.is_dir():
            out += sorted(q for q in p.rglob("*") if q.is_file() and is_capture_name(q) and not q.name.startswith("."))
        else:
            out.append(p)
    return out


RESERVED = ("batch.json", "tcdiag-run.json")


def _safe(name: str) -> str:
    """A folder name that stays inside the batch folder: no separator, no leading dot (never ``..``,
    ``.`` or a hidden name), not one of the batch's own files."""
    s = re.sub(r"[/\\\x00-\x1f]", "_", name).strip().lstrip(".").strip()
    if not s or s.lower() in RESERVED:
        s = f"capture_{s}" if s else "capture"
    return s


def names(paths: list[Path]) -> list[str]:
    """A distinct output folder name per capture: its stem, with its parent's name (or a number) on a
    clash; always one plain name inside the batch folder (a capture named ``...log`` writes to
    ``capture/``, never to ``DIR/..``)."""
    stem = [_safe(re.sub(r"(\.(log|candump|asc|blf|trc|csv|mf4|mdf))?(\.(gz|xz|bz2))?$", "", p.name, flags=re.I) or p.name)
            for p in paths]

    count = Counter(s.lower() for s in stem)
    out, seen = [], {}
    for p, s in zip(paths, stem):
        n = s if count[s.lower()] == 1 else _safe(f"{p.parent.name}_{s}")
        k = seen.get(n.lower(), 0)
        seen[n.lower()] = k + 1
        out.append(n if k == 0 else f"{n}_{k + 1}")
    return out


def _error_line(e: Exception, spec: dict) -> str:
    """A capture's error in one line, the options it names spelled as the caller's ``flags`` say."""
    from .errors import TcdiagError

    text = e.text(spec.get("flags")) if isinstance(e, TcdiagError) else str(e)
    return f"{type(e).__name__}: {text}".splitlines()[0]


def _analyze_job(spec: dict) -> dict:
    from ._tuning import tune_malloc
    from .jobs.analyze import run_analyze

    tune_malloc()
    from .outdir import RunDir

    base = {"capture": spec["capture"], "out": spec["out"]}
    try:
        rd = RunDir(spec["out"], spec["force"], spec["command"])
        with rd as tmp:
            a, paths = run_analyze(spec["capture"], tmp, **spec["kw"])
        L = a.ledger
        return dict(base, ok=True, duration_s=L["duration_s"], distance_mi=L["distance_mi"],
                    converter_loss_wh=L["converter_loss_wh"], engine_braking_wh=L["engine_braking_wh"],
                    kwh_per_mile=L.get("kwh_per_mile"), notes=a.notes, files={k: rd.final(v) for k, v in paths.items()})
    except Exception as e:  # one capture's failure is reported, the others go on
        return dict(base, ok=False, error=_error_line(e, spec))


def _decode_job(spec: dict) -> dict:
    from ._tuning import tune_malloc
    from .jobs.decode import decode_to

    tune_malloc()
    from .outdir import RunDir

    base = {"capture": spec["capture"], "out": spec["out"]}
    try:
        kw = spec["kw"]
        rd = RunDir(spec["out"], spec["force"], spec["command"])
        with rd as tmp:
            frames, decoded, dbcs, summary = decode_to(tmp, spec["capture"], kw.get("dbc"), fmt=kw.get("fmt"),
                                                       strict=kw.get("strict", False), signal_map=kw.get("signal_map"),
                                                       rate_hz=kw.get("rate_hz", 10.0), staleness_s=kw.get("staleness_s"),
                                                       write_frames=kw.get("write_frames", False))
        return dict(base, ok=True, frames=len(frames), signals=len(decoded.signals), skipped=frames.skipped.total,
                    files={k: rd.final(v) for k, v in summary["files"].items()})
    except Exception as e:
        return dict(base, ok=False, error=_error_line(e, spec))


def run_many(kind: str, captures: list[Path], out_dir, kw: dict, force: bool = False, workers: int | None = None,
             command: str = "", on_result=None, flags: dict | None = None) -> dict:
    """Run ``analyze`` or ``decode`` over captures; results in input order and in DIR/batch.json.
    ``flags``: how a capture's error names options (tcdiag.errors.render; the CLI's flags)."""
    from .outdir import BatchDir

    out = Path(out_dir)
    with BatchDir(out, force, command, expect=("batch.json",)) as bd:
        return _run_many(bd, kind, captures, out, kw, force, workers, command, on_result, flags)


def _run_many(bd, kind, captures, out, kw, force, workers, command, on_result, flags=None) -> dict:
    from ._procs import default_workers, run_pool

    specs = [{"capture": str(c), "out": str(out / n), "force": force, "command": command, "kw": kw, "i": i, "flags": flags}
             for i, (c, n) in enumerate(zip(captures, names(captures)))]
    job = _analyze_job if kind == "analyze" else _decode_job
    if workers is None:
        workers = default_workers() if len(specs) >= POOL_FROM else 1
    if workers <= 1:
        results = []
        for s in specs:
            r = job(s)
            results.append(r)
            if on_result:
                on_result(r)
    else:
        results = run_pool(job, specs, workers, on_result,  # a capture whose worker died twice: failed, like any other
                           on_died=lambda s, why: {"capture": s["capture"], "out": s["out"], "ok": False, "error": why})
        order = {s["capture"]: s["i"] for s in specs}
        results.sort(key=lambda r: order.get(r["capture"], 0))
    summary = {"kind": kind, "captures": len(specs), "ok": sum(r["ok"] for r in results),
               "failed": sum(not r["ok"] for r in results), "workers": workers, "results": results}
    bd.write("batch.json", json.dumps(summary, indent=2, default=float), folders=[Path(s["out"]).name for s in specs])
    return summary
