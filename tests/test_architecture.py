"""The layering docs/architecture.md states, checked on the source: a test that fails when a domain
package starts importing a layer above it."""

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "tcdiag"
DOMAIN = ["capture", "decode", "converter", "vehicle", "analysis", "gap", "synth", "plots", "plant", "plantb"]
ABOVE = {"jobs", "cli", "fleet", "live", "batch", "demo", "outdir"}
# what each domain package may import of tcdiag's other packages (the arrows of the picture)
ALLOWED = {
    "capture": set(),
    "decode": {"capture"},
    "converter": set(),
    "vehicle": {"converter"},
    "analysis": {"converter", "vehicle", "decode", "capture"},
    "plots": set(),
    "synth": {"vehicle", "decode", "capture"},
    "gap": {"analysis", "vehicle", "converter", "decode", "capture", "synth", "plots", "plant", "plantb"},
    # the independent plant is written apart from the model it validates: the CAN layer only, never
    # the vehicle model, the converter model, the synth or the diagnosis (docs/plant.md)
    "plant": {"capture", "decode"},
    # the second one, written apart from the model and from the first plant (docs/plantb.md)
    "plantb": {"capture"},
}
SHARED = {"errors", "units", "defaults", "ledger", "trace", "_arrow", "_hashing", "_tuning", "_procs", "cycles", "samples", "fixtures", "__init__"}


def _imports(path: Path) -> set:
    """tcdiag's own modules a file imports: the first component under tcdiag."""
    tree = ast.parse(path.read_text())
    rel = path.relative_to(PKG).with_suffix("")
    here = list(rel.parts[:-1])
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = here[: len(here) - (node.level - 1)] if node.level > 1 else here
                parts = base + (node.module.split(".") if node.module else [])
                if not parts:  # "from .. import x": the names are tcdiag modules
                    out |= {a.name for a in node.names}
                    continue
                out.add(parts[0])
            elif node.module and node.module.split(".")[0] == "tcdiag":
                parts = node.module.split(".")
                out.add(parts[1] if len(parts) > 1 else "__init__")
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] == "tcdiag":
                    out.add(a.name.split(".")[1] if "." in a.name else "__init__")
    return out


@pytest.mark.parametrize("pkg", DOMAIN)
def test_domain_packages_import_only_below_them(pkg):
    bad = {}
    for f in sorted((PKG / pkg).rglob("*.py")):
        got = _imports(f) - {pkg} - SHARED - {"__version__"}
        up = got & ABOVE
        sideways = got - ALLOWED[pkg] - ABOVE
        if up or sideways:
            bad[str(f.relative_to(PKG))] = sorted(up | sideways)
    assert not bad, f"{pkg} imports what the layering forbids: {bad}"


def test_the_checker_sees_a_forbidden_import(tmp_path):
    """The checker itself can fail: a relative import of the jobs layer is seen."""
    f = PKG / "decode" / "_probe_tmp.py"
    f.write_text("from ..jobs.decode import write_decoded\nfrom ..capture import read_capture\n")
    try:
        assert _imports(f) == {"jobs", "capture"}
    finally:
        f.unlink()


def _component_imports(name: str) -> set:
    """What a component of tcdiag (a package or a top-level module) imports of tcdiag's others."""
    files = sorted((PKG / name).rglob("*.py")) if (PKG / name).is_dir() else [PKG / f"{name}.py"]
    return set().union(*(_imports(f) for f in files if f.exists())) - {name, "__version__"}


def _reach(name: str) -> set:
    """Every component ``name`` imports, directly or through the components it imports."""
    seen, todo = set(), [name]
    while todo:
        for n in _component_imports(todo.pop()) - seen:
            seen.add(n)
            todo.append(n)
    return seen


@pytest.mark.parametrize("floor", ["vehicle", "converter", "cycles", "samples", "trace", "ledger", "units"])
def test_the_physics_does_not_reach_the_can_side(floor):
    """The vehicle model and what it stands on (drive cycles, the trace and ledger definitions, the
    converter, units) import nothing of the CAN side, not even through a shared module: a drive cycle
    from a capture is the decoder's (``tcdiag.decode.cycle_from_capture``)."""
    bad = _reach(floor) & ({"capture", "decode", "synth", "analysis", "gap", "plant"} | ABOVE)
    assert not bad, f"{floor} reaches {sorted(bad)}"


def test_the_reach_checker_sees_an_indirect_import():
    """The transitive checker can fail: a shared module importing decode is seen from vehicle."""
    f = PKG / "_probe_tmp_shared.py"
    g = PKG / "vehicle" / "_probe_tmp.py"
    f.write_text("from .decode import decode_capture\n")
    g.write_text("from .._probe_tmp_shared import decode_capture\n")
    try:
        assert "decode" in _reach("vehicle")
    finally:
        f.unlink()
        g.unlink()
