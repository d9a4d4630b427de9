"""A tiny document model rendered to Markdown and to self-contained HTML.

The report is built once as a list of blocks and rendered twice, so ``report.md`` and
``report.html`` can never say different things. The HTML embeds figures as base64 data URIs and
has its style and its one small script inline: it opens offline and references nothing on the
network. Links (:class:`Link`) point at files next to the report (figure PDFs, the CSV tables)
by relative paths, so the report folder can be moved or served as a whole.

The script makes tables marked ``interactive`` sortable (click a column heading) and filterable
(a text box: every word typed must begin a word of the row, so "assisted" does not match
"unassisted"); it is plain DOM code, no library.
"""

from __future__ import annotations

import base64
import struct
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from preshape.text import for_html, for_markdown

__all__ = [
    "Banner",
    "Block",
    "Cell",
    "Code",
    "Contents",
    "Figure",
    "Heading",
    "Link",
    "Paragraph",
    "Table",
    "to_html",
    "to_markdown",
]


@dataclass(frozen=True)
class Link:
    """A link: ``href`` relative to the report directory (or ``#anchor`` within the page)."""

    text: str
    href: str


@dataclass(frozen=True)
class Code:
    """A code span of the report's own text (a command, a path pattern), never a name from a
    log: Markdown shows it as code, HTML as the text between backticks."""

    text: str


#: a table cell or a piece of a paragraph
Cell = str | Link | Code


@dataclass(frozen=True)
class Heading:
    """A section heading; ``anchor`` (when given) is its HTML id, for links within the page."""

    level: int
    text: str
    anchor: str = ""


@dataclass(frozen=True)
class Paragraph:
    """Running text: a string, or pieces of text and links."""

    text: str | Sequence[Cell]


@dataclass(frozen=True)
class Banner:
    """A prominent notice at the top (e.g. that the subjects are simulated)."""

    text: str


@dataclass(frozen=True)
class Contents:
    """A list of links to the page's sections."""

    entries: Sequence[Link]


@dataclass(frozen=True)
class Table:
    """A table; ``interactive`` (an HTML id) makes it sortable and filterable in the page.

    ``sort_keys`` optionally gives, per row, a value per column to sort by (numbers as
    strings, e.g. ``"12.5"``; an empty string sorts last), so a column like "4.10 s (time-out)"
    still sorts numerically.
    """

    header: Sequence[str]
    rows: Sequence[Sequence[Cell]]
    note: str = ""
    interactive: str = ""
    sort_keys: Sequence[Sequence[str]] = ()
    css_class: str = ""


@dataclass(frozen=True)
class Figure:
    """A figure: ``path`` (PNG, for embedding) relative to the report directory, and links to
    the files behind it (its PDF, the CSV of the plotted numbers)."""

    path: str
    title: str
    caption: str
    links: Sequence[Link] = field(default_factory=tuple)
    anchor: str = ""


Block = Heading | Paragraph | Banner | Contents | Table | Figure


def _md_href(href: str) -> str:
    """A link target that cannot end the link early (spaces, parentheses, angle brackets)."""
    return (
        href.replace(" ", "%20").replace("(", "%28").replace(")", "%29")
        .replace("<", "%3C").replace(">", "%3E")
    )  # fmt: skip


def _md_inline(part: Cell, line_start: bool = False) -> str:
    """One piece of text as Markdown: text and link texts literal (:func:`for_markdown`)."""
    if isinstance(part, Link):
        return f"[{for_markdown(part.text, line_start=False)}]({_md_href(part.href)})"
    if isinstance(part, Code):
        return f"`{part.text}`"
    return for_markdown(part, line_start=line_start)


def _md_text(text: str | Sequence[Cell], line_start: bool = True) -> str:
    if isinstance(text, str):
        return for_markdown(text, line_start=line_start)
    return "".join(_md_inline(p, line_start and i == 0) for i, p in enumerate(text))


def _md_cell(cell: Cell) -> str:
    return _md_inline(cell).replace("|", "\\|")


def _md_heading(b: Heading) -> str:
    # a trailing run of # would be read as the heading's closing sequence and dropped
    text = for_markdown(b.text)
    if text.endswith("#"):
        text = text[:-1] + "\\#"
    return f"{'#' * b.level} {text}"


def to_markdown(blocks: Sequence[Block]) -> str:
    """Render ``blocks`` as GitHub-flavoured Markdown.

    Every text is literal (:func:`preshape.text.for_markdown`): names from logs cannot add
    markup, HTML, links or lines; only :class:`Code` pieces (the report's own text) and the
    block structure make Markdown.
    """
    out: list[str] = []
    for b in blocks:
        if isinstance(b, Heading):
            out.append(_md_heading(b))
        elif isinstance(b, Paragraph):
            out.append(_md_text(b.text))
        elif isinstance(b, Banner):
            out.append(f"> **{for_markdown(b.text, line_start=False)}**")
        elif isinstance(b, Contents):
            out.append("\n".join(f"- {for_markdown(e.text, line_start=False)}" for e in b.entries))
        elif isinstance(b, Table):
            lines = ["| " + " | ".join(_md_cell(h) for h in b.header) + " |"]
            lines.append("|" + "|".join("---" for _ in b.header) + "|")
            lines += ["| " + " | ".join(_md_cell(c) for c in row) + " |" for row in b.rows]
            if b.note:
                lines += ["", f"*{for_markdown(b.note, line_start=False)}*"]
            out.append("\n".join(lines))
        else:
            links = " · ".join(_md_inline(x) for x in b.links)
            title = for_markdown(b.title, line_start=False)
            out.append(
                f"![{title}]({_md_href(b.path)})\n\n*{title}.* "
                + for_markdown(b.caption, line_start=False)
                + (f" ({links})" if links else "")
            )
    return "\n\n".join(out) + "\n"


_CSS = """
body { font-family: DejaVu Sans, Helvetica, Arial, sans-serif; max-width: 64em; margin: 2em auto;
       padding: 0 1em; color: #222; line-height: 1.45; }
table { border-collapse: collapse; margin: 0.8em 0; font-size: 0.9em; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: left; vertical-align: top; }
th { background: #f2f2f2; }
.banner { border: 2px solid #D55E00; background: #fff4ec; padding: 0.6em 1em; font-weight: bold; }
figure { margin: 1.5em 0; } figure img { max-width: 100%; height: auto; }
figcaption { font-size: 0.9em; color: #444; }
.note { font-size: 0.85em; color: #555; font-style: italic; }
nav.contents { font-size: 0.9em; columns: 2; border-left: 3px solid #ddd; padding-left: 1em; }
nav.contents a { display: block; }
table.summary { font-size: 1em; } table.summary td:nth-child(n+2) { white-space: nowrap; }
table.interactive { font-size: 0.8em; } table.interactive td { white-space: nowrap; }
.scroll { overflow-x: auto; }
table.interactive th { cursor: pointer; user-select: none; }
table.interactive th[aria-sort=ascending]::after { content: " \\25B2"; }
table.interactive th[aria-sort=descending]::after { content: " \\25BC"; }
.filter { margin: 0.5em 0; } .filter input { width: 24em; padding: 0.2em 0.4em; }
.filter output { margin-left: 1em; color: #555; font-size: 0.9em; }
a { color: #0060a0; }
"""

# Sort: click a heading (again to reverse); cells sort by data-k when given (numbers compared
# as numbers, empty last), else by their text. Filter: rows in which every typed word begins a
# word of the row's text.
_SCRIPT = """
(function () {
  function key(cell) {
    var k = cell.hasAttribute('data-k') ? cell.getAttribute('data-k') : cell.textContent;
    k = k.trim();
    if (k === '') { return null; }
    return /^-?[0-9]+([.][0-9]+)?(e[-+]?[0-9]+)?$/i.test(k) ? parseFloat(k) : k.toLowerCase();
  }
  function compare(a, b) {
    if (a === null) { return b === null ? 0 : 1; }
    if (b === null) { return -1; }
    if (typeof a === typeof b) { return a < b ? -1 : (a > b ? 1 : 0); }
    return typeof a === 'number' ? -1 : 1;
  }
  document.querySelectorAll('table.interactive').forEach(function (table) {
    var body = table.tBodies[0];
    var heads = table.tHead.rows[0].cells;
    Array.prototype.forEach.call(heads, function (th, col) {
      th.setAttribute('title', 'sort by this column');
      th.addEventListener('click', function () {
        var dir = th.getAttribute('aria-sort') === 'ascending' ? -1 : 1;
        Array.prototype.forEach.call(heads, function (h) { h.removeAttribute('aria-sort'); });
        th.setAttribute('aria-sort', dir === 1 ? 'ascending' : 'descending');
        var rows = Array.prototype.slice.call(body.rows);
        rows.sort(function (r, s) {
          return dir * compare(key(r.cells[col]), key(s.cells[col]));
        });
        rows.forEach(function (r) { body.appendChild(r); });
      });
    });
    var input = document.getElementById(table.id + '-filter');
    var count = document.getElementById(table.id + '-count');
    function filter() {
      var words = input.value.toLowerCase().split(/\\s+/).filter(Boolean);
      var shown = 0;
      Array.prototype.forEach.call(body.rows, function (r) {
        var text = ' ' + Array.prototype.map.call(r.cells, function (c) {
          return c.textContent;
        }).join(' ').toLowerCase().split(/\\s+/).join(' ');
        var ok = words.every(function (w) { return text.indexOf(' ' + w) >= 0; });
        r.hidden = !ok;
        shown += ok ? 1 : 0;
      });
      count.value = shown + ' of ' + body.rows.length + ' rows shown';
    }
    if (input) { input.addEventListener('input', filter); filter(); }
  });
})();
"""


def _png_size(data: bytes) -> tuple[int, int] | None:
    """Width and height of a PNG from its IHDR chunk (None if ``data`` is not a PNG)."""
    if data[:8] != b"\x89PNG\r\n\x1a\n" or data[12:16] != b"IHDR":
        return None
    width, height = struct.unpack(">II", data[16:24])
    return int(width), int(height)


def _html_inline(part: Cell) -> str:
    if isinstance(part, Link):
        return f'<a href="{for_html(part.href)}">{for_html(part.text)}</a>'
    if isinstance(part, Code):
        return for_html(f"`{part.text}`")
    return for_html(part)


def _html_text(text: str | Sequence[Cell]) -> str:
    return for_html(text) if isinstance(text, str) else "".join(_html_inline(p) for p in text)


def _html_table(b: Table) -> list[str]:
    out = []
    classes = " ".join(c for c in (b.css_class, "interactive" if b.interactive else "") if c)
    attrs = (f' id="{for_html(b.interactive)}"' if b.interactive else "") + (
        f' class="{classes}"' if classes else ""
    )
    if b.interactive:
        tid = for_html(b.interactive)
        out.append(
            f'<div class="filter"><label>Filter: <input type="search" id="{tid}-filter" '
            f'placeholder="e.g. S03 assisted knob"></label> <output id="{tid}-count"></output>'
            "</div>"
        )
    if b.interactive:
        out.append('<div class="scroll">')
    out.append(f"<table{attrs}><thead><tr>" + "".join(f"<th>{for_html(h)}</th>" for h in b.header))
    out.append("</tr></thead><tbody>")
    for i, row in enumerate(b.rows):
        keys = b.sort_keys[i] if i < len(b.sort_keys) else ()
        cells = []
        for j, c in enumerate(row):
            k = f' data-k="{for_html(keys[j])}"' if j < len(keys) else ""
            cells.append(f"<td{k}>{_html_inline(c)}</td>")
        out.append("<tr>" + "".join(cells) + "</tr>")
    out.append("</tbody></table>" + ("</div>" if b.interactive else ""))
    if b.note:
        out.append(f'<p class="note">{for_html(b.note)}</p>')
    return out


def to_html(blocks: Sequence[Block], title: str, root: Path) -> str:
    """Render ``blocks`` as one self-contained HTML page; figures are read from under ``root``.

    PNGs are drawn at 2× their CSS size (their pixel width over two), so they are sharp on
    HiDPI screens and the usual size elsewhere.
    """
    esc = for_html
    out = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        f"<title>{esc(title)}</title><style>{_CSS}</style></head><body>",
    ]
    interactive = False
    for b in blocks:
        if isinstance(b, Heading):
            anchor = f' id="{esc(b.anchor)}"' if b.anchor else ""
            out.append(f"<h{b.level}{anchor}>{esc(b.text)}</h{b.level}>")
        elif isinstance(b, Paragraph):
            out.append(f"<p>{_html_text(b.text)}</p>")
        elif isinstance(b, Banner):
            out.append(f'<div class="banner">{esc(b.text)}</div>')
        elif isinstance(b, Contents):
            out.append(
                '<nav class="contents">' + "".join(_html_inline(e) for e in b.entries) + "</nav>"
            )
        elif isinstance(b, Table):
            interactive = interactive or bool(b.interactive)
            out.extend(_html_table(b))
        else:
            raw = (root / b.path).read_bytes()
            size = _png_size(raw)
            dims = f' width="{size[0] // 2}" height="{size[1] // 2}"' if size else ""
            data = base64.b64encode(raw).decode("ascii")
            links = " · ".join(_html_inline(x) for x in b.links)
            anchor = f' id="{esc(b.anchor)}"' if b.anchor else ""
            out.append(
                f'<figure{anchor}><img alt="{esc(b.title)}"{dims} '
                f'src="data:image/png;base64,{data}">'
                f"<figcaption><b>{esc(b.title)}.</b> {esc(b.caption)}"
                + (f" ({links})" if links else "")
                + "</figcaption></figure>"
            )
    if interactive:
        out.append(f"<script>{_SCRIPT}</script>")
    out.append("</body></html>")
    return "\n".join(out) + "\n"
