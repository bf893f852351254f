"""`tcdiag simulate -o DIR`: a simulation's trace.parquet and ledger.json, or a comparison's compare.json."""

from __future__ import annotations

import json
from pathlib import Path

SIMULATION_FILES = ("trace.parquet", "ledger.json")
COMPARE_FILES = ("compare.json",)


def write_simulation(out_dir: str | Path, r) -> dict:
    """A :class:`tcdiag.vehicle.model.SimResult` as ``trace.parquet`` (every sample) and
    ``ledger.json`` (its energy ledger). Returns the paths written, by name."""
    out = Path(out_dir)
    paths = {"trace": out / "trace.parquet", "ledger": out / "ledger.json"}
    r.trace.to_parquet(paths["trace"], index=False)
    paths["ledger"].write_text(json.dumps(r.ledger, indent=2, default=float))
    return paths


def write_compare(out_dir: str | Path, res: dict) -> dict:
    """A :func:`tcdiag.vehicle.compare.compare` result (both formulations, baseline and with the
    effect, full ledgers) as ``compare.json``. Returns the path written, by name."""
    p = Path(out_dir) / "compare.json"
    p.write_text(json.dumps(res, indent=2, default=float))
    return {"compare": p}
