"""Intermittent Quantile Tracking: the recurrence, its coverage, its guarantee, bad input."""

import zlib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lerobot_conformal.iqt import IntermittentQuantileTracker
from lerobot_conformal.streams import score_stream

T = 20_000


def run_intermittent(scores, p, rng, alpha, weighted=True, lr=0.05, window=100):
    """Feed a stream with labels by Bernoulli(p_t) coin flips; return the err of EVERY step
    (the test knows every score; the tracker sees only the labelled ones) and the tracker."""
    tracker = IntermittentQuantileTracker(alpha, lr, window=window)
    p = np.broadcast_to(np.asarray(p, dtype=float), scores.shape)
    labelled = rng.random(scores.shape) < p
    miss = np.empty(scores.shape, dtype=bool)
    for t, s in enumerate(scores):
        miss[t] = s > float(tracker.q)
        tracker.update(s, float(p[t]) if weighted else 1.0, observed=bool(labelled[t]))
    return miss, tracker, labelled


def test_fixed_step_full_feedback_is_plain_quantile_tracking():
    rng = np.random.default_rng(0)
    scores = rng.normal(size=(500, 3))
    alpha, lr = 0.1, 0.07
    tracker = IntermittentQuantileTracker(alpha, lr, shape=(3,), window=None, q0=0.3)
    q = [0.3, 0.3, 0.3]
    for s in scores:
        err = tracker.update(s, 1.0)
        expected_err = [s[j] > q[j] for j in range(3)]
        q = [q[j] + lr * ((1.0 if s[j] > q[j] else 0.0) - alpha) for j in range(3)]
        assert list(err) == expected_err
        np.testing.assert_allclose(tracker.q, q, rtol=0, atol=1e-12)


def test_window_step_uses_largest_recent_score():
    tracker = IntermittentQuantileTracker(0.5, 0.1, window=3)
    q = 0.0
    history = []
    for s in [2.0, -5.0, 1.0, 0.5, 0.25, 0.1]:
        history.append(abs(s))
        gamma = 0.1 * max(history[-3:])
        q = q + gamma * ((1.0 if s > q else 0.0) - 0.5)
        tracker.update(s, 1.0)
        assert float(tracker.q) == pytest.approx(q, abs=1e-12)


def test_decaying_schedule_shrinks_the_step():
    tracker = IntermittentQuantileTracker(0.2, 1.0, window=None, schedule="decaying", decay_eps=0.0)
    q = 0.0
    for n, s in enumerate([1.0, 1.0, 3.0, 0.0, 5.0], start=1):
        q += n**-0.5 * ((1.0 if s > q else 0.0) - 0.2)
        tracker.update(s, 1.0)
        assert float(tracker.q) == pytest.approx(q, abs=1e-12)


@pytest.mark.parametrize("kind", ["iid", "step_change", "slow_drift", "heavy_tailed"])
@pytest.mark.parametrize("p", [0.2, 0.5, 1.0])
@pytest.mark.parametrize("alpha", [0.05, 0.1, 0.2])
def test_all_step_coverage_with_intermittent_labels(kind, p, alpha):
    rng = np.random.default_rng(zlib.crc32(f"{kind}-{p}-{alpha}".encode()))
    scores = score_stream(kind, T, rng)
    miss, tracker, labelled = run_intermittent(scores, p, rng, alpha)
    assert abs(miss.mean() - alpha) <= 0.01, (kind, p, alpha, miss.mean())
    # The tracker's own 1/p-weighted estimate of all-step miscoverage agrees as well.
    assert abs(float(tracker.weighted_miscoverage) - miss.mean()) <= 0.02
    assert int(tracker.labels_seen) == labelled.sum()
    assert int(tracker.steps_seen) == T


@settings(max_examples=60, deadline=None)
@given(
    scores=st.lists(st.floats(0.0, 10.0), min_size=1, max_size=400),
    lr=st.floats(0.01, 2.0),
    alpha=st.floats(0.01, 0.5),
    q0_frac=st.floats(0.0, 1.0),
)
def test_full_feedback_bound_on_adversarial_sequences(scores, lr, alpha, q0_frac):
    """|(1/T) sum err_t - alpha| <= (B + gamma) / (T gamma) for scores in [0, B], q0 in [0, B]."""
    B = 10.0
    tracker = IntermittentQuantileTracker(alpha, lr, window=None, q0=q0_frac * B)
    errs = [bool(tracker.update(s, 1.0)) for s in scores]
    n = len(scores)
    assert abs(np.mean(errs) - alpha) <= (B + lr) / (n * lr) + 1e-9


def test_score_dependent_labels_need_the_inverse_probability_weight():
    """A robot asks more when the score is large: p_t high for large scores, low for small.
    IQT fed the true p keeps all-step coverage; without 1/p it sees mostly large scores and
    over-covers."""
    alpha = 0.1
    results = {}
    for weighted in (True, False):
        rng = np.random.default_rng(7)
        scores = rng.exponential(1.0, T)
        # p is fixed before the coin flip from what the robot can see, which correlates
        # with the score (here: directly from it).
        p = np.where(scores > 1.5, 0.9, 0.05)
        miss, _, _ = run_intermittent(scores, p, rng, alpha, weighted=weighted)
        results[weighted] = miss.mean()
    print(
        f"all-step miscoverage at alpha={alpha}: with 1/p {results[True]:.4f}, without {results[False]:.4f}"
    )
    assert abs(results[True] - alpha) <= 0.01
    assert abs(results[False] - alpha) > 0.04


def test_state_dict_round_trip_continues_identically():
    rng = np.random.default_rng(3)
    a = IntermittentQuantileTracker(0.1, 0.05, shape=(4, 2), window=10, schedule="decaying")
    for _ in range(50):
        a.update(rng.normal(size=(4, 2)), 0.5, observed=rng.random((4, 2)) < 0.5)
    b = IntermittentQuantileTracker(0.1, 0.05, shape=(4, 2), window=10, schedule="decaying")
    b.load_state_dict(a.state_dict())
    for key, value in a.state_dict().items():
        np.testing.assert_array_equal(b.state_dict()[key], value)
    for _ in range(30):
        s, obs = rng.normal(size=(4, 2)), rng.random((4, 2)) < 0.5
        np.testing.assert_array_equal(a.update(s, 0.3, obs), b.update(s, 0.3, obs))
    np.testing.assert_array_equal(a.q, b.q)
    np.testing.assert_array_equal(a.weighted_miscoverage, b.weighted_miscoverage)


def test_reset_and_statistics():
    tracker = IntermittentQuantileTracker(0.1, 0.1, shape=(2,), q0=[1.0, 2.0])
    tracker.update([5.0, 0.0], 0.5, observed=[True, False])
    assert tracker.labels_seen.tolist() == [1, 0]
    assert tracker.steps_seen.tolist() == [1, 1]
    assert tracker.labelled_miscoverage[0] == 1.0 and np.isnan(tracker.labelled_miscoverage[1])
    assert tracker.weighted_miscoverage.tolist() == [2.0, 0.0]
    tracker.reset()
    np.testing.assert_array_equal(tracker.q, [1.0, 2.0])
    assert tracker.labels_seen.tolist() == [0, 0]


def test_inactive_trackers_do_not_count_steps():
    tracker = IntermittentQuantileTracker(0.1, 0.1, shape=(2,))
    tracker.update([1.0, np.nan], 1.0, observed=[True, False], active=[True, False])
    assert tracker.steps_seen.tolist() == [1, 0]
    with pytest.raises(ValueError, match="subset of active"):
        tracker.update([1.0, 1.0], 1.0, observed=[True, True], active=[True, False])


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_scores_raise_and_leave_state_untouched(bad):
    tracker = IntermittentQuantileTracker(0.1, 0.1, shape=(2, 3))
    tracker.update(np.ones((2, 3)), 1.0)
    before = tracker.state_dict()
    scores = np.ones((2, 3))
    scores[1, 2] = bad
    with pytest.raises(ValueError, match=r"\(1, 2\)="):
        tracker.update(scores, 1.0)
    for key, value in before.items():
        np.testing.assert_array_equal(tracker.state_dict()[key], value)
    # A NaN where nothing is observed is a placeholder, not an error.
    observed = np.ones((2, 3), dtype=bool)
    observed[1, 2] = False
    tracker.update(scores, 1.0, observed=observed)


@pytest.mark.parametrize("p", [0.0, -0.1, 1.5, np.nan])
def test_probability_out_of_range_raises(p):
    tracker = IntermittentQuantileTracker(0.1, 0.1, shape=(2,))
    with pytest.raises(ValueError, match=r"p must be in \(0, 1\]"):
        tracker.update([1.0, 1.0], p)
    with pytest.raises(ValueError, match=r"p must be in \(0, 1\]"):
        tracker.update([1.0, 1.0], [0.5, p])
    assert tracker.labels_seen.tolist() == [0, 0]


def test_p_is_clamped_below_by_p_min():
    tracker = IntermittentQuantileTracker(0.1, 1.0, window=None, p_min=0.01)
    tracker.update(1.0, 1e-9)
    assert float(tracker.q) == pytest.approx(0.9 / 0.01)


def test_shape_mismatch_names_both_shapes():
    tracker = IntermittentQuantileTracker(0.1, 0.1, shape=(3, 2))
    with pytest.raises(ValueError, match=r"\(2, 3\).*\(3, 2\)"):
        tracker.update(np.ones((2, 3)), 1.0)
    with pytest.raises(ValueError, match=r"\(3,\).*\(3, 2\)"):
        tracker.update(np.ones((3, 2)), np.ones(3) * 0.5)
    with pytest.raises(ValueError, match=r"\(2,\).*\(3, 2\)"):
        IntermittentQuantileTracker(0.1, 0.1, shape=(3, 2), q0=[1.0, 2.0])
    state = tracker.state_dict()
    state["q"] = np.zeros(5)
    with pytest.raises(ValueError, match="'q' has shape"):
        tracker.load_state_dict(state)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(alpha=0.0, lr=0.1), "alpha"),
        (dict(alpha=1.0, lr=0.1), "alpha"),
        (dict(alpha=0.1, lr=0.0), "lr"),
        (dict(alpha=0.1, lr=0.1, window=0), "window"),
        (dict(alpha=0.1, lr=0.1, schedule="cosine"), "schedule"),
        (dict(alpha=0.1, lr=0.1, p_min=0.0), "p_min"),
        (dict(alpha=0.1, lr=0.1, q0=np.nan), "q0"),
    ],
)
def test_bad_settings_raise(kwargs, message):
    with pytest.raises(ValueError, match=message):
        IntermittentQuantileTracker(**kwargs)
