"""The Gaussian HMM against hmmlearn, the paper's fitting equations, and the model file."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from preshape.model import GaussianHMM, ModelError, paper_transmat
from tests.model.hmmlearn_reference import reference


def random_model(rng: np.random.Generator, n: int, d: int | None = None, spread: float = 1.0):
    """A random full-covariance HMM with overlapping emissions."""
    d = n if d is None else d
    pi = rng.dirichlet(np.ones(n))
    A = rng.dirichlet(np.ones(n) * 2.0, size=n) + np.eye(n) * 2.0
    A /= A.sum(axis=1, keepdims=True)
    means = rng.normal(scale=spread, size=(n, d))
    covars = []
    for _ in range(n):
        M = rng.normal(size=(d, d))
        covars.append(M @ M.T / d + 0.3 * np.eye(d))
    return GaussianHMM(pi, A, means, np.array(covars))


def sample(model: GaussianHMM, T: int, seed: int) -> np.ndarray:
    X, _ = reference(model).sample(T, random_state=seed)
    return X


@pytest.mark.parametrize("n", [2, 3, 4, 5, 6])
def test_viterbi_equals_hmmlearn_decode(n: int) -> None:
    rng = np.random.default_rng(100 + n)
    model = random_model(rng, n)
    ref = reference(model)
    for T in (1, 17, 10_000 if n in (2, 6) else 2_000):
        X = sample(model, T, seed=n * 7 + T)
        logp, states = model.decode(X)
        ref_logp, ref_states = ref.decode(X, algorithm="viterbi")
        np.testing.assert_array_equal(states, ref_states)
        assert logp == pytest.approx(ref_logp, rel=1e-10, abs=1e-8)


@pytest.mark.parametrize("n", [2, 4, 6])
def test_score_and_log_emission_equal_hmmlearn(n: int) -> None:
    rng = np.random.default_rng(200 + n)
    model = random_model(rng, n, d=3)
    ref = reference(model)
    X = sample(model, 3_000, seed=n)
    assert model.score(X) == pytest.approx(ref.score(X), rel=1e-10)
    np.testing.assert_allclose(
        model.log_emission(X), ref._compute_log_likelihood(X), rtol=1e-10, atol=1e-10
    )


def test_filter_equals_independent_forward_in_probability_space() -> None:
    rng = np.random.default_rng(3)
    model = random_model(rng, 4)
    X = sample(model, 400, seed=3)
    # independent: densities from scipy, forward recursion with per-frame normalisation
    from scipy.stats import multivariate_normal

    b = np.stack(
        [multivariate_normal(model.means_[j], model.covars_[j]).pdf(X) for j in range(4)], axis=1
    )
    alpha = model.startprob_ * b[0]
    post = [alpha / alpha.sum()]
    for t in range(1, len(X)):
        alpha = (post[-1] @ model.transmat_) * b[t]
        post.append(alpha / alpha.sum())
    np.testing.assert_allclose(np.exp(model.filter(X)), np.array(post), rtol=1e-9, atol=1e-12)
    ref_post = reference(model).predict_proba(X[:1])
    np.testing.assert_allclose(np.exp(model.filter(X[:1])), ref_post, rtol=1e-9)


def test_eq6_paper_transition_matrix() -> None:
    np.testing.assert_array_equal(paper_transmat(2), [[0.9, 0.1], [0.1, 0.9]])
    A4 = paper_transmat(4)
    assert np.all(np.diag(A4) == 0.9)
    off = A4[~np.eye(4, dtype=bool)]
    assert np.all(off == 0.1 / 3)
    with pytest.raises(ModelError, match="transmat"):
        paper_transmat(1)


def test_eqs_7_8_on_a_hand_computable_example() -> None:
    # state 0: frames (1, 0), (3, 0) and, in a second sequence, (2, 3):
    #   μ = (2, 1); deviations (-1,-1), (1,-1), (0, 2) -> Σ = [[2, 0], [0, 6]] / 3 (1/τ)
    # state 1: frames (0, 1), (0, -1): μ = (0, 0), Σ = [[0, 0], [0, 1]] (singular)
    seqs = [
        np.array([[1.0, 0.0], [3.0, 0.0]]),
        np.array([[2.0, 3.0]]),
        np.array([[0, 1], [0, -1.0]]),
    ]
    model = GaussianHMM.fit_labelled(seqs, [0, 0, 1], ridge=0.5, names=["knob", "plate"])
    np.testing.assert_allclose(model.means_, [[2.0, 1.0], [0.0, 0.0]])
    np.testing.assert_allclose(model.covars_[0], np.array([[2, 0], [0, 6]]) / 3 + 0.5 * np.eye(2))
    np.testing.assert_allclose(model.covars_[1], [[0.5, 0.0], [0.0, 1.5]])
    assert model.n_train_ == (3, 2)
    assert model.ridge_ == 0.5
    assert model.transmat_source_ == "paper"
    np.testing.assert_array_equal(model.startprob_, [0.5, 0.5])
    np.testing.assert_array_equal(model.transmat_, [[0.9, 0.1], [0.1, 0.9]])
    assert model.names == ("knob", "plate")


def test_singular_covariance_without_ridge_names_the_state() -> None:
    seqs = [np.array([[1.0, 0.0], [3.0, 0.0]]), np.array([[0, 1], [0, -1.0]])]
    with pytest.raises(ModelError, match=r"covars\[0\] \(state 'knob'\).*positive definite"):
        GaussianHMM.fit_labelled(seqs, [0, 1], ridge=0.0, names=["knob", "plate"])


def test_mask_zeroes_impossible_configurations() -> None:
    rng = np.random.default_rng(0)
    seqs = [rng.normal(size=(20, 3)) + j for j in range(3)]
    model = GaussianHMM.fit_labelled(seqs, [0, 1, 2], mask=[False, True, False])
    np.testing.assert_array_equal(model.startprob_, [0.5, 0.0, 0.5])
    _, states = model.decode(seqs[1][:1])
    assert states[0] != 1


def test_counted_transitions() -> None:
    rng = np.random.default_rng(1)
    labels = [np.array([0, 0, 0, 1, 1, 2]), np.array([2, 2, 0, 0])]
    seqs = [rng.normal(size=(len(lab), 3)) for lab in labels]
    seqs[0][:3] += 5.0
    # transitions: 0->0 x3 (two in seq 1, one in seq 2), 0->1, 1->1, 1->2, 2->2, 2->0
    counts = np.array([[3, 1, 0], [0, 1, 1], [1, 0, 1]], dtype=float)
    model = GaussianHMM.fit_labelled(seqs, labels, transmat="counted", pseudocount=0.0)
    np.testing.assert_allclose(model.transmat_, counts / counts.sum(axis=1, keepdims=True))
    smoothed = GaussianHMM.fit_labelled(seqs, labels, transmat="counted", pseudocount=1.0)
    np.testing.assert_allclose(
        smoothed.transmat_, (counts + 1) / (counts + 1).sum(axis=1, keepdims=True)
    )
    assert smoothed.transmat_source_ == "counted"
    assert smoothed.training_["transition_counts"] == counts.astype(int).tolist()


def test_json_round_trip_is_lossless() -> None:
    rng = np.random.default_rng(5)
    seqs = [rng.normal(size=(50, 3)) / 3.0 + j for j in range(3)]
    model = GaussianHMM.fit_labelled(seqs, [0, 1, 2], names=["a", "b", "c"], transmat="counted")
    text = model.to_json()
    back = GaussianHMM.from_json(text)
    for attr in ("startprob_", "transmat_", "means_", "covars_"):
        np.testing.assert_array_equal(getattr(back, attr), getattr(model, attr))
    assert back.names == model.names
    assert back.ridge_ == model.ridge_
    assert back.n_train_ == model.n_train_
    assert back.transmat_source_ == "counted"
    assert back.to_json() == text
    assert back.sha256() == model.sha256()
    d = json.loads(text)
    assert d["format"] == "preshape.hmm"
    assert d["version"] == 1
    X = seqs[1]
    assert back.decode(X)[1].tolist() == model.decode(X)[1].tolist()
    other = GaussianHMM.from_json(text.replace('"a"', '"z"'))
    assert other.sha256() != model.sha256()


def test_save_and_load_round_trip(tmp_path) -> None:
    model = GaussianHMM([0.5, 0.5], paper_transmat(2), [[1.0, -1.0], [-1.0, 1.0]], [np.eye(2)] * 2)
    path = tmp_path / "m" / "hmm.json"
    model.save(path)
    assert GaussianHMM.load(path).sha256() == model.sha256()
    with pytest.raises(ModelError, match=r"missing\.json: model file not found"):
        GaussianHMM.load(tmp_path / "missing.json")


def _good_dict() -> dict:
    model = GaussianHMM([0.5, 0.5], paper_transmat(2), [[1.0, -1.0], [-1.0, 1.0]], [np.eye(2)] * 2)
    return json.loads(model.to_json())


@pytest.mark.parametrize(
    ("mutate", "field"),
    [
        (lambda d: d.pop("means"), "means"),
        (lambda d: d.update(format="other"), "format"),
        (lambda d: d.update(version=2), "version"),
        (lambda d: d.update(startprob=[0.7, 0.7]), "startprob"),
        (lambda d: d.update(transmat=[[0.9, 0.2], [0.1, 0.9]]), "transmat"),
        (lambda d: d.update(transmat=[[1.0]]), "transmat"),
        (lambda d: d.update(means=[[1.0, 2.0, 3.0]] * 2), "covars"),
        (lambda d: d.update(means=[["x", 1.0], [1.0, 1.0]]), "means"),
        (lambda d: d.update(covars=[[[1.0, 2.0], [2.0, 1.0]], [[1, 0], [0, 1]]]), "covars"),
        (lambda d: d.update(covars=[[[1.0, 0.5], [0.0, 1.0]], [[1, 0], [0, 1]]]), "covars"),
        (lambda d: d.update(names=["a"]), "names"),
        (lambda d: d.update(names=5), "names"),
        (lambda d: d.update(n_train="many"), "n_train"),
        (lambda d: d.update(training=[1]), "training"),
        (lambda d: d.update(ridge=-1.0), "ridge"),
        (lambda d: d.update(n_train=[1]), "n_train"),
        (lambda d: d.update(n_states=3), "n_states"),
        (lambda d: d.update(transmat_source="magic"), "transmat_source"),
    ],
)
def test_malformed_model_file_names_the_field(mutate, field: str) -> None:
    d = _good_dict()
    mutate(d)
    with pytest.raises(ModelError, match=field):
        GaussianHMM.from_json(json.dumps(d), source="hmm.json")


def test_invalid_json_and_non_object() -> None:
    with pytest.raises(ModelError, match="not valid JSON"):
        GaussianHMM.from_json("{", source="hmm.json")
    with pytest.raises(ModelError, match="JSON object"):
        GaussianHMM.from_json("[1, 2]", source="hmm.json")


def test_fit_labelled_with_a_given_transition_matrix() -> None:
    rng = np.random.default_rng(4)
    seqs = [rng.normal(size=(30, 2)) + j for j in range(2)]
    A = [[0.8, 0.2], [0.3, 0.7]]
    model = GaussianHMM.fit_labelled(seqs, [0, 1], transmat=A)
    np.testing.assert_array_equal(model.transmat_, A)
    assert model.transmat_source_ == "given"
    with pytest.raises(ModelError, match="transmat"):
        GaussianHMM.fit_labelled(seqs, [0, 1], transmat=[[0.8, 0.3], [0.3, 0.7]])
    with pytest.raises(ModelError, match="transmat"):
        GaussianHMM.fit_labelled(seqs, [0, 1], transmat="learned")  # type: ignore[arg-type]


def test_constructor_validates_shapes_and_probabilities() -> None:
    I2 = [np.eye(2)] * 2
    with pytest.raises(ModelError, match="means"):
        GaussianHMM([0.5, 0.5], paper_transmat(2), [[1.0, 2.0]], I2)
    with pytest.raises(ModelError, match="row 1"):
        GaussianHMM([0.5, 0.5], [[0.9, 0.1], [0.5, 0.6]], [[1.0, 2.0]] * 2, I2)
    with pytest.raises(ModelError, match="finite"):
        GaussianHMM([0.5, 0.5], paper_transmat(2), [[np.nan, 2.0]] * 2, I2)
    with pytest.raises(ModelError, match="labels"):
        GaussianHMM.fit_labelled([np.zeros((3, 2))], [0, 1])
    with pytest.raises(ModelError, match=r"state 1 \('b'\) has no training frames"):
        GaussianHMM.fit_labelled([np.eye(2)], [0], names=["a", "b"])
    with pytest.raises(ModelError, match="X"):
        GaussianHMM([0.5, 0.5], paper_transmat(2), [[1.0, 2.0]] * 2, I2).decode(np.zeros((3, 3)))


def test_parameters_are_read_only() -> None:
    model = GaussianHMM([0.5, 0.5], paper_transmat(2), [[1.0, 2.0]] * 2, [np.eye(2)] * 2)
    with pytest.raises(ValueError):
        model.means_[0, 0] = 5.0


def test_baum_welch_never_decreases_the_log_likelihood() -> None:
    rng = np.random.default_rng(21)
    truth = random_model(rng, 3)
    seqs = [sample(truth, 300, seed=k) for k in range(4)]
    start = GaussianHMM(
        np.full(3, 1 / 3), paper_transmat(3), truth.means_ + 0.3, truth.covars_ * 1.5, ridge=1e-6
    )
    for update in ("t", "stmc"):
        fitted = start.fit_baum_welch(seqs, n_iter=15, tol=-np.inf, update=update)
        history = fitted.training_["baum_welch"]["log_likelihoods"]
        assert len(history) == 15
        final = sum(fitted.score(X) for X in seqs)
        steps = np.diff([*history, final])
        assert np.all(steps >= -1e-7 * abs(final)), steps
        assert final > history[0]
    assert fitted.transmat_source_ == "baum_welch"


def test_baum_welch_transitions_equal_hmmlearn_with_fixed_emissions() -> None:
    rng = np.random.default_rng(22)
    truth = random_model(rng, 3)
    seqs = [sample(truth, 400, seed=10 + k) for k in range(3)]
    start = GaussianHMM(np.full(3, 1 / 3), paper_transmat(3), truth.means_, truth.covars_)
    ours = start.fit_baum_welch(seqs, n_iter=8, tol=-np.inf, update="t")
    ref = reference(start)
    ref.params = "t"
    ref.n_iter = 8
    ref.tol = -np.inf
    ref.fit(np.concatenate(seqs), lengths=[len(X) for X in seqs])
    np.testing.assert_allclose(ours.transmat_, ref.transmat_, rtol=1e-7, atol=1e-10)
    np.testing.assert_allclose(
        ours.training_["baum_welch"]["log_likelihoods"], ref.monitor_.history, rtol=1e-10
    )
    np.testing.assert_array_equal(ours.means_, start.means_)


def test_baum_welch_converges_and_round_trips() -> None:
    rng = np.random.default_rng(23)
    truth = random_model(rng, 2)
    seqs = [sample(truth, 500, seed=1)]
    fitted = GaussianHMM([0.5, 0.5], paper_transmat(2), truth.means_, truth.covars_).fit_baum_welch(
        seqs, n_iter=500, tol=1e-8
    )
    info = fitted.training_["baum_welch"]
    assert info["converged"]
    assert info["n_iter"] < 500
    assert GaussianHMM.from_json(fitted.to_json()).sha256() == fitted.sha256()
    with pytest.raises(ModelError, match="update"):
        fitted.fit_baum_welch(seqs, update="x")


def test_non_numeric_inputs_raise_model_error_naming_the_argument() -> None:
    """Strings or ragged lists reach np.asarray at every entry point; none may leak a
    ValueError out of the package."""
    from preshape.model import GraspConfigurations, observations, scale_angular_velocity

    hmm = GaussianHMM(
        np.array([0.5, 0.5]),
        paper_transmat(2),
        np.array([[0.0, 0.0], [1.0, 1.0]]),
        np.stack([np.eye(2)] * 2),
    )
    calls = {
        "X": lambda: hmm.decode([["a", "b"]]),
        "obs": lambda: hmm.log_emission([["a", "b"]]),
        "sequences[0]": lambda: GaussianHMM.fit_labelled([[["a", "b"]]], [np.array([0])]),
        "o": lambda: hmm.online().step(["a", "b"]),
        "z": lambda: observations("abc", np.eye(3)),
        "omega_i": lambda: scale_angular_velocity([[1.0], [1.0, 2.0]], np.ones(3)),
        "desired_rotations": lambda: GraspConfigurations.from_desired_frames(
            ["a", "b"], np.eye(3), np.zeros((2, 3))
        ),
    }
    for field, call in calls.items():
        with pytest.raises(ModelError, match=rf"^{re.escape(field)}: expected"):
            call()


def test_replace_changes_only_what_it_is_given() -> None:
    rng = np.random.default_rng(11)
    X = [rng.normal(size=(40, 3)) + k for k in range(3)]
    labels = [np.full(40, k) for k in range(3)]
    fitted = GaussianHMM.fit_labelled(X, labels, names=["a", "b", "c"], ridge=1e-4)
    A = paper_transmat(3)[::-1].copy()
    swapped = fitted.replace(transmat=A, transmat_source="given")
    np.testing.assert_array_equal(swapped.transmat_, A)
    assert swapped.transmat_source_ == "given"
    kept = json.loads(fitted.to_json())
    got = json.loads(swapped.to_json())
    for d in (kept, got):
        d.pop("transmat")
        d.pop("transmat_source")
    assert got == kept
    assert json.loads(fitted.replace().to_json()) == json.loads(fitted.to_json())
    with pytest.raises(ModelError, match=r"replace: unknown argument\(s\) \['diag'\]"):
        fitted.replace(diag=0.5)
    with pytest.raises(ModelError, match="transmat"):
        fitted.replace(transmat=np.ones((3, 3)))


@pytest.mark.parametrize("n", [2, 4])
def test_kernel_arrays_give_the_models_log_densities_and_logs(n: int) -> None:
    """What a compiled step reads: eq. 5 from wt/bias/lognorm equals log_emission, and the logs
    of π and A; fresh copies, so the kernel's record cannot alias the model."""
    model = random_model(np.random.default_rng(12), n)
    k = model.kernel_arrays()
    X = sample(model, 40, seed=3)
    d = model.n_features
    logb = np.empty((len(X), n))
    for t, o in enumerate(X):
        for j in range(n):
            s = 0.0
            for r in range(d):
                y = sum(o[c] * k.wt[c, r * n + j] for c in range(r + 1)) - k.bias[r * n + j]
                s += y * y
            logb[t, j] = k.lognorm[j] - s
    np.testing.assert_allclose(logb, model.log_emission(X), rtol=0, atol=1e-12)
    with np.errstate(divide="ignore"):
        np.testing.assert_array_equal(k.log_startprob, np.log(model.startprob_))
        np.testing.assert_array_equal(k.log_transmat, np.log(model.transmat_))
    np.testing.assert_array_equal(k.transmat, model.transmat_)
    for a in k:
        assert a.dtype == np.float64
        assert a.flags.c_contiguous
    k.transmat[0, 0] = -1.0
    assert model.transmat_[0, 0] != -1.0


def _paper_like_fit() -> GaussianHMM:
    """The paper's two configurations (knob from above, plate from the side), four labelled
    trials of 300 frames of a noisy gripper axis, fitted by eqs. 7-8 and then
    8 Baum-Welch iterations of every parameter."""
    from preshape.model import observations

    rng = np.random.default_rng(2024)
    C = np.array([[0.0, 0.0, -1.0], [0.0, -1.0, 0.0]])
    seqs, labels = [], []
    for k in range(4):
        z = -C[k % 2] + rng.normal(scale=0.35, size=(300, 3))
        z /= np.linalg.norm(z, axis=1, keepdims=True)
        seqs.append(observations(z, C))
        labels.append(k % 2)
    start = GaussianHMM.fit_labelled(seqs, labels, names=["knob", "plate"])
    return start.fit_baum_welch(seqs, n_iter=8, tol=-np.inf, update="stmc")


def test_baum_welch_model_file_keeps_its_bytes() -> None:
    """Issue 30: untangling model's import circle (EM now builds each model by ``replace``) and
    dropping the second log-sum-exp copy left the fitted model file the same bytes; the hash
    was taken from the file the code before the change wrote."""
    import hashlib

    text = _paper_like_fit().to_json()
    assert len(text) == 1510
    digest = hashlib.sha256(text.encode("utf-8")).hexdigest()
    assert digest == "7b02e99815f249ec4965d1c52f2efdd83e6346efe22215ce9c0bc3ba6457b719"


def test_the_log_sum_exp_equals_scipys() -> None:
    from scipy.special import logsumexp

    from preshape.model.baum_welch import _logsumexp

    rng = np.random.default_rng(31)
    a = rng.normal(scale=50.0, size=(40, 5, 5))
    a[3] = -np.inf  # a slice of impossible transitions: -inf, not nan
    a[5, 2] = -np.inf
    for axis in (0, 1, 2):
        ours = _logsumexp(a, axis=axis)
        with np.errstate(divide="ignore"):
            ref = logsumexp(a, axis=axis)
        np.testing.assert_array_equal(np.isneginf(ours), np.isneginf(ref))
        finite = np.isfinite(ref)
        np.testing.assert_allclose(ours[finite], ref[finite], rtol=1e-14, atol=0.0)
