"""``report.html``: one self-contained page (tables, and the plots as base64 PNG data URIs)
beside each ``report.json`` of fit, diagnose and sweep, to open in a browser or mail.
"""

from __future__ import annotations

import base64
import html
import re
from collections.abc import Sequence
from pathlib import Path

from capper_tune.paths import write_text
from capper_tune.summary import Doc

__all__ = ["render_html", "write_html"]

_CSS = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 1200px; padding: 0 1em; color: #222; }
table { border-collapse: collapse; margin: 0.5em 0 1.2em; font-size: 0.92em; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: right; }
th { background: #f2f2f2; } td:first-child, th:first-child { text-align: left; }
img { max-width: 100%; border: 1px solid #ddd; margin: 0.4em 0; }
figure { margin: 1em 0; } figcaption { color: #555; font-size: 0.9em; }
code { background: #f4f4f4; padding: 0 0.2em; }
"""


def _inline(text: str) -> str:
    """Escape, then the two Markdown marks the summaries use: **bold** and `code`."""
    s = html.escape(text)
    s = re.sub(r"\*\*(.+?)\*\*", r"<b>\1</b>", s)
    return re.sub(r"`(.+?)`", r"<code>\1</code>", s)


def render_html(doc: Doc, plots: Sequence[Path] = (), source: str = "") -> str:
    """The page: title, the document's blocks, then each plot as an embedded PNG."""
    out = ["<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">', f"<title>{html.escape(doc.title)}</title>",
           f"<style>{_CSS}</style></head><body>", f"<h1>{html.escape(doc.title)}</h1>"]
    if source:
        out.append(f"<p><small>{_inline(source)}</small></p>")
    for b in doc.blocks:
        if b[0] == "h":
            out.append(f"<h2>{_inline(b[1])}</h2>")
        elif b[0] == "p":
            out.append(f"<p>{_inline(b[1])}</p>")
        else:
            _, header, rows = b
            out.append("<table><thead><tr>" + "".join(f"<th>{_inline(h)}</th>" for h in header) + "</tr></thead><tbody>")
            out += ["<tr>" + "".join(f"<td>{_inline(c)}</td>" for c in r) + "</tr>" for r in rows]
            out.append("</tbody></table>")
    if plots:
        out.append("<h2>plots</h2>")
    for p in plots:
        data = base64.b64encode(Path(p).read_bytes()).decode("ascii")
        name = html.escape(Path(p).name)
        out.append(f'<figure><img alt="{name}" src="data:image/png;base64,{data}"><figcaption>{name}</figcaption></figure>')
    out.append("</body></html>")
    return "\n".join(out) + "\n"


def write_html(path: Path, doc: Doc, plots: Sequence[Path] = (), source: str = "") -> Path:
    """Write :func:`render_html` to ``path``; returns it."""
    write_text(path, render_html(doc, plots, source))
    return path
