"""The one page shell of tcdiag's HTML reports: the analysis (`analyze`: report.html), the gap
diagnosis (`gap diagnose`: report.html) and the fleet (`fleet report`: index.html and one page per
district). Each report renders its own body; the head, the style and the way figures are laid in
(plotly.js inline once, before the first figure) are here.

One figure per page (the analysis's figure pages) keeps plotly's own page (`jobs/analyze.py:
figure_page`), which loads a plotly.js written beside it.
"""

from __future__ import annotations

import html

CSS = """body{font-family:system-ui,-apple-system,Segoe UI,Helvetica,Arial,sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;color:#222}
table{border-collapse:collapse;margin:1em 0;font-size:14px} td,th{border:1px solid #ccc;padding:4px 8px;text-align:right}
th{background:#f3f3f3;font-weight:600} td:first-child,th:first-child,td.l,th.l{text-align:left}
h1{font-size:1.6rem} h2{margin-top:2rem;font-size:1.25rem} .fig{margin:1.5rem 0} code{background:#f4f4f4;padding:0 .2rem}
.answer{font-size:1.3em;font-weight:600} tr.out{background:#fdecea} .note{color:#555;font-size:14px}"""


def page(title: str, body: str) -> str:
    """A whole self-contained page: ``title`` as text (escaped here), ``body`` as HTML."""
    return (f'<!doctype html>\n<html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}</title>\n'
            f"<style>\n{CSS}\n</style></head><body>\n{body}\n</body></html>\n")


def figure_blocks(figs: dict, tag: str = "div") -> list[str]:
    """Each plotly figure of ``figs`` (name -> figure) as ``<tag class="fig" id="fig-NAME">``, plotly.js
    inline in the first one only."""
    out = []
    for i, (k, f) in enumerate(figs.items()):
        out.append(f'<{tag} class="fig" id="fig-{k}">'
                   + f.to_html(full_html=False, include_plotlyjs="inline" if i == 0 else False, div_id=f"plot-{k}") + f"</{tag}>")
    return out
