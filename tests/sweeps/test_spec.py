"""Sweep files: validation names the offending key; grids and random samples expand exactly."""

from __future__ import annotations

import itertools
import json
import tomllib
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from preshape.sweeps import PARAMETERS, SweepError, expand_points, load_sweep, parse_sweep
from preshape.sweeps.points import canonical_json, point_hash
from preshape.sweeps.spec import RandomRange

REPO = Path(__file__).resolve().parents[2]
BASE = {"kind": "closed-loop", "seed": 1}

HEAD = """
[sweep]
study = "smoke"
subjects = 2
trials_per_subject = 1
"""


def test_unknown_parameter_is_named():
    with pytest.raises(SweepError, match=r"\[grid\] s_upp: unknown parameter 's_upp'"):
        parse_sweep(HEAD + "[grid]\ns_upp = [1.0, 2.0]\n", path="x.toml")


def test_unknown_sweep_key_is_named():
    with pytest.raises(SweepError, match=r"x.toml: \[sweep\] has unknown key\(s\) \['subject'\]"):
        parse_sweep("[sweep]\nstudy='smoke'\nsubject=3\n[grid]\ns_up=[1.0]\n", path="x.toml")


def test_empty_value_list_is_named():
    with pytest.raises(SweepError, match=r"\[grid\] s_down: empty list of values"):
        parse_sweep(HEAD + "[grid]\ns_up = [1.0]\ns_down = []\n", path="x.toml")


def test_grid_without_parameters_is_an_error():
    with pytest.raises(SweepError, match=r"the \[grid\] table names no parameter"):
        parse_sweep(HEAD + "[grid]\n", path="x.toml")


def test_unknown_population_field_is_named():
    text = HEAD + "[grid]\n[grid.population]\nspeed_scale = [1.0]\n"
    with pytest.raises(SweepError, match=r"population.speed_scale: unknown operator population"):
        parse_sweep(text, population_fields=frozenset({"direction_error_deg"}))
    spec = parse_sweep(text, population_fields=frozenset({"speed_scale"}))
    assert spec.values == {"population.speed_scale": (1.0,)}


@pytest.mark.parametrize(
    ("body", "message"),
    [
        # replay's own rule (replay.types.config_problem), not a second statement of it
        ("s_up = [0.0]", r"s_up: expected a factor in \(0, 100\], got 0.0"),
        ("transmat_diagonal = [1.0]", r"transmat_diagonal: value 1.0 must be strictly between"),
        ("window = [2.5]", r"window: expected a int"),
        ("decoder = ['hmm']", r"decoder: value 'hmm' is not one of \['viterbi', 'filter'\]"),
        ("scaling_mode = [true]", r"scaling_mode: expected a str"),
        ("s_up = {low = 1.0, high = 2.0}", r"s_up: a grid takes a list of values"),
    ],
)
def test_invalid_values_are_named(body: str, message: str):
    with pytest.raises(SweepError, match=message):
        parse_sweep(HEAD + "[grid]\n" + body + "\n", path="x.toml")


def test_study_xor_tables():
    with pytest.raises(SweepError, match="exactly one of 'study'"):
        parse_sweep("[sweep]\n[grid]\ns_up=[1.0]\n")
    with pytest.raises(SweepError, match=r"'model' .* is required with 'tables'"):
        parse_sweep("[sweep]\ntables='t'\n[grid]\ns_up=[1.0]\n")


def test_grid_is_the_cartesian_product_in_file_order():
    spec = parse_sweep(HEAD + "[grid]\ns_up = [1, 3.0]\ns_down = [0.1, 0.2, 0.5]\n")
    points = expand_points(spec, BASE)
    got = [(p.params["s_up"], p.params["s_down"]) for p in points]
    assert got == list(itertools.product([1.0, 3.0], [0.1, 0.2, 0.5]))
    for p in points:  # the paper's values where the sweep does not vary them
        assert p.params["window"] == 100
        assert p.params["transmat_diagonal"] == 0.9
        assert p.params["decoder"] == "viterbi"
    assert len({p.hash for p in points}) == 6


def test_viterbi_points_ignore_the_filter_threshold():
    spec = parse_sweep(
        HEAD + "[grid]\ndecoder = ['viterbi', 'filter']\nfilter_threshold = [0.6, 0.9]\n"
    )
    points = expand_points(spec, BASE)
    assert [(p.params["decoder"], p.params["filter_threshold"]) for p in points] == [
        ("viterbi", None),
        ("filter", 0.6),
        ("filter", 0.9),
    ]


def test_point_hash_is_sha256_of_canonical_json_and_sees_the_base():
    import hashlib

    params = {"s_up": 3.0, "window": 100}
    doc = {"base": BASE, "params": params, "population": {}}
    expected = hashlib.sha256(
        json.dumps(doc, sort_keys=True, separators=(",", ":")).encode()
    ).hexdigest()
    assert point_hash(params, {}, BASE) == expected
    assert point_hash(params, {}, {**BASE, "seed": 2}) != expected
    assert point_hash({"window": 100, "s_up": 3.0}, {}, dict(reversed(BASE.items()))) == expected


@settings(max_examples=50, deadline=None)
@given(st.floats(0.01, 100.0, allow_nan=False), st.floats(0.01, 100.0, allow_nan=False))
def test_canonical_json_round_trips_floats_exactly(a: float, b: float):
    assert json.loads(canonical_json({"a": a, "b": [b]})) == {"a": a, "b": [b]}


def test_random_sampling_is_reproducible_and_in_range():
    text = HEAD.replace("[sweep]", "[sweep]\nseed = 11") + (
        "[random]\nsamples = 40\n"
        "s_up = {low = 1.0, high = 6.0, log = true}\n"
        "window = {low = 20, high = 200}\n"
        "decoder = ['viterbi', 'filter']\n"
    )
    spec = parse_sweep(text)
    assert spec.values["s_up"] == RandomRange(1.0, 6.0, True)
    a = expand_points(spec, BASE)
    b = expand_points(parse_sweep(text), BASE)
    assert [p.hash for p in a] == [p.hash for p in b]
    assert len(a) == 40
    for p in a:
        assert 1.0 <= p.params["s_up"] < 6.0
        assert isinstance(p.params["window"], int)
        assert 20 <= p.params["window"] <= 200
    assert {p.params["decoder"] for p in a} == {"viterbi", "filter"}
    other = expand_points(parse_sweep(text.replace("seed = 11", "seed = 12")), BASE)
    assert [p.params["s_up"] for p in other] != [p.params["s_up"] for p in a]


def test_every_parameter_default_is_valid():
    for p in PARAMETERS.values():
        assert p.check(p.default) == ""
        assert not p.choices or p.default in p.choices


def _example_sweep_files() -> list[Path]:
    """The sweep files of sweeps/specs/ (beside them, the sensitivity analysis's prior files,
    which have a [sensitivity] table instead of [sweep] and are tested with it)."""
    files = sorted((REPO / "sweeps" / "specs").glob("*.toml"))
    return [p for p in files if "sensitivity" not in tomllib.loads(p.read_text("utf-8"))]


def test_the_example_sweep_files_are_there():
    assert {p.name for p in _example_sweep_files()} >= {"paper_neighbourhood.toml", "smoke.toml"}


@pytest.mark.parametrize("path", _example_sweep_files(), ids=lambda p: p.name)
def test_example_sweep_files_validate(path: Path):
    from preshape.sweeps.cli import population_fields

    spec = load_sweep(path, population_fields=population_fields())
    assert spec.kind == "closed-loop"
    assert len(expand_points(spec, BASE)) >= 2


def test_population_factors_need_a_study():
    text = "[sweep]\ntables='t'\nmodel='m.json'\n[grid]\n[grid.population]\npeak_speed=[0.5]\n"
    with pytest.raises(SweepError, match=r"population.peak_speed: an open-loop sweep"):
        parse_sweep(text, population_fields=frozenset({"peak_speed"}))
    with pytest.raises(SweepError, match=r"population.peak_speed: value 0.0 must be > 0"):
        parse_sweep(
            HEAD + "[grid]\n[grid.population]\npeak_speed=[0.0]\n",
            population_fields=frozenset({"peak_speed"}),
        )


def test_paper_neighbourhood_contains_the_paper_setting():
    from preshape.sweeps import PAPER_SETTING

    spec = load_sweep(REPO / "sweeps" / "specs" / "paper_neighbourhood.toml")
    points = expand_points(spec, BASE)
    paper = {k: v for k, v in PAPER_SETTING.items() if k != "filter_threshold"}
    assert sum(all(p.params[k] == v for k, v in paper.items()) for p in points) == 1
