"""The mutation list (tools/mutants.toml, run by `make mutate`) stays true to the code: every
planted bug's snippet still occurs in its file as often as the list says, and its tests exist. A
refactor that moves a snippet fails here, so the mutant is edited with the code instead of
silently testing nothing."""

import importlib.util
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("tcdiag_tools_mutate", ROOT / "tools" / "mutate.py")
mutate = importlib.util.module_from_spec(spec)
sys.modules["tcdiag_tools_mutate"] = mutate  # dataclasses look their module up
spec.loader.exec_module(mutate)


def test_every_mutant_still_applies():
    mutants, classes = mutate.load()
    assert len(mutants) >= 50 and {"clock", "live", "units", "gap", "fleet"} <= set(classes)
    stale = {m.id: why for m in mutants if (why := mutate.stale(m))}
    assert not stale, f"update tools/mutants.toml with the code: {stale}"


def test_a_stale_snippet_is_reported(tmp_path):
    lst = tmp_path / "m.toml"
    lst.write_text('[classes]\nunits = "x"\n[[mutant]]\nid = "u.x"\nclass = "units"\nfile = "tcdiag/units.py"\n'
                   "original = '''MPH = 0.5 '''\nmutated = '''MPH = 0.6 '''\ntests = [\"tests/test_units.py\"]\n")
    (m,), _ = mutate.load(lst)
    assert "occurs 0 time(s)" in mutate.stale(m)
    assert mutate.main(["--list", str(lst), "--check"]) == 2
