"""``preshape.text``: a name from a log is shown literally on a terminal, in Markdown, HTML,
CSV and matplotlib figures, and an ordinary name is left exactly as it is."""

from __future__ import annotations

import pytest

from preshape.text import (
    for_csv_cell,
    for_html,
    for_markdown,
    for_mathtext,
    for_terminal,
    from_csv_cell,
    literal_figure_text,
    visible,
)

ORDINARY = ("knob", "plate_to_knob", "S01-compare-003", "knob → plate", "n_subjects − 1")


@pytest.mark.parametrize("name", ORDINARY)
def test_ordinary_names_are_left_as_they_are(name: str) -> None:
    assert for_terminal(name) == name
    assert for_markdown(name) == name
    assert for_csv_cell(name) == name
    assert for_mathtext(name) == name


def test_terminal_escape_sequences_and_bidi_overrides_are_shown_not_obeyed() -> None:
    """Issue 29 class 23: control characters and bidi overrides in a name reach the terminal
    (screen cleared, title set, the line reordered)."""
    clear, title = "\x1b[2J\x1b[H", "\x1b]0;pwned\x07"
    shown = for_terminal(f"knob{clear}{title}\u202egnp.exe\u2066x\u2069\x9b\r\n")
    assert not any(ord(c) < 0x20 or 0x7F <= ord(c) <= 0x9F for c in shown)
    assert not set(shown) & {chr(c) for c in [*range(0x202A, 0x202F), *range(0x2066, 0x206A)]}
    assert shown == (
        "knob\\x1b[2J\\x1b[H\\x1b]0;pwned\\x07\\u202egnp.exe\\u2066x\\u2069\\x9b\\x0d\\x0a"
    )
    assert visible("a\u2028b") == "a\\u2028b"


def test_html_escapes_markup_and_shows_controls() -> None:
    """Issue 29 class 23: the HTML page shows a bidi override as an escape, not obeyed."""
    assert for_html('<script>alert("x")</script>\u202e') == (
        "&lt;script&gt;alert(&quot;x&quot;)&lt;/script&gt;\\u202e"
    )


@pytest.mark.parametrize(
    ("name", "expected"),
    [
        ("<script>alert(1)</script>", "&lt;script>alert(1)&lt;/script>"),
        ("# Injected heading", "\\# Injected heading"),
        ("> quoted", "\\> quoted"),
        ("- item", "\\- item"),
        ("+ item", "\\+ item"),
        ("1. item", "1\\. item"),
        ("    code", "code"),
        ("[click](javascript:alert(1))", "\\[click\\](javascript:alert(1))"),
        ("![img](http://x/t.png)", "!\\[img\\](http://x/t.png)"),
        ("`code` *em* ~~del~~ _u_", "\\`code\\` \\*em\\* \\~\\~del\\~\\~ \\_u\\_"),
        ("a\\b", "a\\\\b"),
        ("x &amp; y", "x &amp;amp; y"),
        ("line\n# two", "line\\\\x0a# two"),
    ],
)
def test_markdown_shows_every_name_literally(name: str, expected: str) -> None:
    """Issue 29 class 23: report.md carried raw <script> tags and injected headings."""
    assert for_markdown(name) == expected


def test_markdown_inside_a_line_keeps_its_line_start_characters() -> None:
    assert for_markdown("# x", line_start=False) == "# x"
    assert for_markdown("- x", line_start=False) == "- x"


@pytest.mark.parametrize(
    ("cell", "expected"),
    [
        ("=cmd|' /C calc'!A0", "'=cmd|' /C calc'!A0"),
        ('+HYPERLINK("http://x")', '\'+HYPERLINK("http://x")'),
        ("@SUM(A1:A9)", "'@SUM(A1:A9)"),
        ("-2+3", "'-2+3"),
        ("\tx", "'\tx"),
        ("\rx", "'\rx"),
        ("'quoted", "''quoted"),
        ("knob", "knob"),
        ("", ""),
    ],
)
def test_csv_cells_that_a_spreadsheet_would_run_get_a_quote(cell: str, expected: str) -> None:
    """Issue 29 class 23: CSV cells starting with = + - @ tab or CR are prefixed (OWASP);
    a cell that starts with a quote gets one more, so reading back is exact."""
    assert for_csv_cell(cell) == expected
    assert from_csv_cell(for_csv_cell(cell)) == cell


def test_mathtext_dollars_are_escaped_and_drawn_literally() -> None:
    """Issue 29 class 22: a `$` pair in a name starts matplotlib's mathtext."""
    from matplotlib.text import Text

    name = r"knob $\frac{1}{0}$ $x^2$ \$"
    shown, is_math = Text()._preprocess_math(for_mathtext(name))
    assert (shown, is_math) == (name, False)


def test_a_figure_drawn_with_literal_text_takes_a_dollar_name_as_written(tmp_path) -> None:
    """Issue 29 class 22: the figure modules (replay, sweeps) draw names from logs through
    literal_figure_text: `$\\frac{1}{0}$ $\\nosuchmacro$` in a title and a tick label is
    neither typeset nor a crash; without it the same figure fails in mathtext."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.text import Text

    name = r"knob $\frac{1}{0}$ $x^2$ $\nosuchmacro$"

    def draw(path) -> list[Text]:
        fig, ax = plt.subplots()
        ax.set_title(name)
        ax.set_xticks([0], [name])
        fig.savefig(path, format="png")
        plt.close(fig)
        return [t for t in fig.findobj(Text) if t.get_text() == name]

    texts = literal_figure_text(draw)(tmp_path / "ok.png")
    assert len(texts) >= 2  # the title and the tick label
    assert all(t._preprocess_math(name) == (name, False) for t in texts)
    with pytest.raises(ValueError, match="nosuchmacro"):
        draw(tmp_path / "crash.png")
    plt.close("all")
