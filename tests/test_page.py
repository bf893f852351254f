"""The one page shell of the HTML reports (tcdiag/jobs/page.py)."""

from pathlib import Path

import plotly.graph_objects as go

from tcdiag.jobs.page import CSS, figure_blocks, page

PKG = Path(__file__).resolve().parents[1] / "tcdiag"


def test_page_escapes_its_title_and_keeps_the_body():
    p = page("bus <7> & co", "<h1>x</h1>")
    assert "<title>bus &lt;7&gt; &amp; co</title>" in p and "\n<h1>x</h1>\n</body></html>\n" in p
    assert p.startswith("<!doctype html>") and CSS in p


def test_figures_carry_plotly_js_once():
    from plotly.offline import get_plotlyjs

    js = get_plotlyjs()[:200]  # the library's own text, inlined once
    figs = {"a": go.Figure(go.Scatter(x=[0, 1], y=[1, 2])), "b": go.Figure(go.Bar(x=[1], y=[3]))}
    blocks = figure_blocks(figs, tag="section")
    assert [b[:32] for b in blocks] == ['<section class="fig" id="fig-a">', '<section class="fig" id="fig-b">']
    assert sum(js in b for b in blocks) == 1 and js in blocks[0]
    assert 'id="plot-a"' in blocks[0] and 'id="plot-b"' in blocks[1]


def test_the_reports_write_no_head_of_their_own():
    """Only the shell (and the analysis's one-figure page, which is plotly's own) writes a head."""
    heads = {str(f.relative_to(PKG)) for f in PKG.rglob("*.py") if "<!doctype" in f.read_text().lower()}
    assert heads == {"jobs/page.py", "jobs/analyze.py"}
    assert (PKG / "jobs/analyze.py").read_text().lower().count("<!doctype") == 1  # figure_page
