"""``preshape.io.safe_component``: a name from a log becomes one path component; a name too
long is cut with a hash of the whole name, a name that fits is left as it was."""

from __future__ import annotations

import pytest

from preshape.io import safe_component, safe_name


@pytest.mark.parametrize(
    ("name", "expected"),
    [
        ("S01-compare-003", "S01-compare-003"),
        ("knob_to_plate", "knob_to_plate"),
        ("../../escape", "_._.._escape"),
        ("-rf", "_rf"),
        ("", "_"),
        ("x" * 128, "x" * 128),
    ],
)
def test_names_that_fit_are_sanitised_as_before(name: str, expected: str) -> None:
    assert safe_component(name) == expected


def test_long_names_that_differ_after_the_cut_stay_apart() -> None:
    """Issue 29 class 24: trial ids that differed after their 128th character collapsed into
    one, and a 300-character name cut to 128 left no room for ".png"."""
    a, b = "t" * 300 + "a", "t" * 300 + "b"
    ca, cb = safe_component(a), safe_component(b)
    assert ca != cb
    assert ca == safe_component(a)  # stable
    assert len(ca) == 123
    assert ca.startswith("t" * 110 + "-")
    assert safe_name(ca + ".png", "figure") == ca + ".png"  # room for a suffix
    short = safe_component("k" * 300, max_len=128 - len("fig10_") - len(".png"))
    assert len("fig10_" + short + ".png") <= 128


def test_trial_ids_that_differ_after_128_characters_stay_two_trials() -> None:
    """Issue 29 class 24: trial ids from logs go through ingest's safe_id, which cut them to
    128 characters: two trials whose ids differ after that became one."""
    from preshape.ingest.logfile import safe_id

    a, b = safe_id("S01-" + "x" * 200 + "-001"), safe_id("S01-" + "x" * 200 + "-002")
    assert a != b
    assert max(len(a), len(b)) <= 128
    assert safe_id("S01-test-003") == "S01-test-003"
