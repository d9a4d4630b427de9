"""Text from logs made safe for where it is shown: terminals, Markdown, HTML, CSV, figures.

Names in logs (configurations, tasks, subjects, trial ids, study names, error messages that
quote them) are untrusted: a terminal obeys the escape sequences in them, Markdown and HTML
render the markup in them, a spreadsheet runs a cell that starts with ``=`` and matplotlib
typesets what stands between two ``$``. Every writer of such a text passes it through the one
function here for its medium, so a hostile name is shown literally and an ordinary name is left
exactly as it is (the same bytes as without the escaping).

- :func:`visible`: control characters (C0, DEL, C1), bidirectional overrides and isolates
  (U+202A–U+202E, U+2066–U+2069, and the marks U+200E, U+200F, U+061C) and line or paragraph
  separators become their Python escapes (``\\x1b``, ``\\u202e``), so they are seen, not obeyed.
- :func:`for_terminal`: :func:`visible` (a name printed to stdout or stderr).
- :func:`for_html`: :func:`visible`, then HTML-escaped (``&``, ``<``, ``>``, quotes).
- :func:`for_markdown`: :func:`visible`, then every character that Markdown (GitHub's
  dialect) could read as markup is escaped; see its docstring for the rules.
- :func:`for_csv_cell`: the OWASP rule against CSV (formula) injection: a text cell that
  begins with ``=``, ``+``, ``-``, ``@``, a tab or a carriage return gets a leading ``'``.
- :func:`for_mathtext`: ``$`` escaped as ``\\$``, so matplotlib draws it instead of starting
  mathtext; :func:`literal_figure_text` instead draws a whole figure with mathtext and TeX
  off (what the figure modules use: one switch covers every text of the figure, tick labels
  and legends included; never both, a ``\\$`` drawn without mathtext shows its backslash).
"""

from __future__ import annotations

import contextlib
import functools
import html
import re
from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING, Any, TypeVar, cast

if TYPE_CHECKING:
    import pandas as pd
    from matplotlib.typing import RcKeyType

__all__ = [
    "CSV_FORMULA_STARTS",
    "LITERAL_TEXT_RC",
    "csv_safe_frame",
    "csv_unescape_frame",
    "for_csv_cell",
    "for_html",
    "for_markdown",
    "for_mathtext",
    "for_terminal",
    "from_csv_cell",
    "literal_figure_text",
    "visible",
    "visible_text",
]

#: The characters a spreadsheet reads as the start of a formula (OWASP, CSV injection).
CSV_FORMULA_STARTS = ("=", "+", "-", "@", "\t", "\r")

# C0 controls, DEL, C1 controls; bidi embeddings/overrides (202A-202E), isolates (2066-2069),
# marks (200E, 200F, 061C); line and paragraph separators (2028, 2029)
_INVISIBLE = re.compile(
    "[\x00-\x1f\x7f-\x9f\u061c\u200e\u200f\u2028\u2029\u202a-\u202e\u2066-\u2069]"
)


def _escape_char(match: re.Match[str]) -> str:
    code = ord(match.group(0))
    return f"\\x{code:02x}" if code < 0x100 else f"\\u{code:04x}"


def visible(text: str) -> str:
    """``text`` with controls, bidi overrides and line separators as visible escapes."""
    return _INVISIBLE.sub(_escape_char, text)


def for_terminal(text: str) -> str:
    """``text`` safe to print: nothing in it can clear the screen, set the title or reorder
    the line (:func:`visible`)."""
    return visible(text)


def for_html(text: str) -> str:
    """``text`` as HTML character data or an attribute value: :func:`visible`, then escaped."""
    return html.escape(visible(text))


# always markup, wherever they stand (the backslash first: it escapes the others)
_MD_ALWAYS = re.compile(r"([\\`*~\[\]])")
# a block that starts here: heading, quote, list item, setext underline, table pipe, HTML, +/=
_MD_LINE_START = re.compile(r"^(?:([#>+=|-])|(\d+)([.)]))")


def _md_underscores(text: str) -> str:
    """Escape ``_`` except inside a word (``n_subjects``, ``knob_to_plate`` stay as they are):
    only a ``_`` next to a non-word character can open or close emphasis."""
    out = []
    for i, ch in enumerate(text):
        if ch == "_":
            before = text[i - 1] if i > 0 else " "
            after = text[i + 1] if i + 1 < len(text) else " "
            if not (before.isalnum() and after.isalnum()):
                out.append("\\_")
                continue
        out.append(ch)
    return "".join(out)


def for_markdown(text: str, line_start: bool = True) -> str:
    """``text`` as literal Markdown (GitHub-flavoured): shown as written, never as markup.

    - :func:`visible` first: a newline or a control character cannot start a line or reach
      the reader's terminal.
    - ``&`` and ``<`` become ``&amp;`` and ``&lt;`` (no HTML tag, comment, entity or
      autolink); ``>`` is harmless inside a line and escaped at its start.
    - ``\\``, `````, ``*``, ``~``, ``[`` and ``]`` are always backslash-escaped (no code span,
      emphasis, strike-through, link, image or reference); ``_`` unless inside a word.
    - ``line_start``: the text begins a line, so a leading ``#``, ``>``, ``-``, ``+``, ``=``,
      ``|`` or ``1.`` / ``1)`` is escaped too (no heading, quote, list, setext
      underline or table row), and leading spaces are dropped (no indented code block).

    A ``|`` inside a table cell is the table writer's to escape (``\\|``).
    """
    out = visible(text).replace("&", "&amp;").replace("<", "&lt;")
    out = _md_underscores(_MD_ALWAYS.sub(r"\\\1", out))
    if line_start:
        out = _MD_LINE_START.sub(_md_block_start, out.lstrip(" "), count=1)
    return out


def _md_block_start(match: re.Match[str]) -> str:
    """``\\#`` for a marker character; ``1\\.`` for an ordered-list number."""
    if match.group(1):
        return "\\" + match.group(1)
    return match.group(2) + "\\" + match.group(3)


def for_csv_cell(text: str) -> str:
    """A text cell that a spreadsheet will not run as a formula (OWASP: prefix with ``'``).

    A cell that already starts with ``'`` gets one more, so :func:`from_csv_cell` gives the
    exact text back. Only for text cells: a number (a negative one too) is written as is.
    """
    return "'" + text if text.startswith((*CSV_FORMULA_STARTS, "'")) else text


def csv_safe_frame(df: pd.DataFrame) -> pd.DataFrame:
    """``df`` with :func:`for_csv_cell` applied to every text cell (object, string and
    categorical columns); numeric columns are untouched, so a negative number stays a number.
    Returns ``df`` itself when no cell needs a prefix (ordinary tables keep their bytes)."""
    import pandas as pd  # only where a table is written

    out = df
    for column in df.columns:
        values = df[column]
        if pd.api.types.is_numeric_dtype(values.dtype) or pd.api.types.is_bool_dtype(values.dtype):
            continue
        cells = values.astype(object)
        escaped = cells.map(lambda v: for_csv_cell(v) if isinstance(v, str) else v)
        if not escaped.equals(cells):
            if out is df:
                out = df.copy()
            out[column] = escaped
    return out


def csv_unescape_frame(df: pd.DataFrame) -> pd.DataFrame:
    """The inverse of :func:`csv_safe_frame` for a table read back with pandas."""
    out = df
    for column in df.columns:
        if df[column].dtype != object:
            continue
        cells = df[column]
        restored = cells.map(lambda v: from_csv_cell(v) if isinstance(v, str) else v)
        if not restored.equals(cells):
            if out is df:
                out = df.copy()
            out[column] = restored
    return out


def from_csv_cell(text: str) -> str:
    """The cell as it was before :func:`for_csv_cell` (for readers of our own CSVs)."""
    return text[1:] if text.startswith("'") else text


def for_mathtext(text: str) -> str:
    """``text`` drawn literally by matplotlib: every ``$`` escaped (``\\$``), so no pair of
    them starts mathtext (a name with ``$\\frac{1}{0}$`` would crash the figure)."""
    return text.replace("$", r"\$")


#: rcParams under which matplotlib draws every text as written: no mathtext, no TeX.
LITERAL_TEXT_RC: dict[RcKeyType, bool] = {"text.parse_math": False, "text.usetex": False}

_F = TypeVar("_F", bound=Callable[..., Any])


def _visible_lines(text: str) -> str:
    """:func:`visible` line by line: a label's own line breaks stay line breaks."""
    return "\n".join(visible(line) for line in text.split("\n"))


@contextlib.contextmanager
def visible_text() -> Iterator[None]:
    """While the block draws matplotlib figures, every text given to a figure (titles,
    labels, legends, annotations, tick labels: all pass through ``Text.set_text``) is made
    :func:`visible`, line breaks kept. A control character in a name from a log is then drawn
    as its escape (``\\x1b``), in the figure as on the terminal, and never reaches the font
    (where matplotlib warns "Glyph 27 missing", quoting the raw ESC to stderr). Ordinary
    text is passed on as it is (the same bytes); nested blocks patch once."""
    from matplotlib.text import Text

    original = Text.set_text
    if getattr(original, "_preshape_visible", False):
        yield
        return

    def set_text(self: Text, s: Any) -> None:
        if isinstance(s, str) and _INVISIBLE.search(s.replace("\n", "")):
            s = _visible_lines(s)
        original(self, s)

    set_text._preshape_visible = True  # type: ignore[attr-defined]
    Text.set_text = set_text  # type: ignore[method-assign]
    try:
        yield
    finally:
        Text.set_text = original  # type: ignore[method-assign]


def literal_figure_text(func: _F) -> _F:
    """Run ``func`` (a function that draws and saves a matplotlib figure) with
    :data:`LITERAL_TEXT_RC`: every title, label, legend, tick label and annotation it makes,
    names from logs among them, is drawn literally (a ``$`` is a dollar sign), control
    characters as visible escapes (:func:`visible_text`)."""

    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        import matplotlib  # only where a figure is drawn

        with matplotlib.rc_context(LITERAL_TEXT_RC), visible_text():
            return func(*args, **kwargs)

    return cast("_F", wrapper)
