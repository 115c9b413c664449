"""Chunk intervals on top of IQT: score groups, delayed horizons, warm start, bad input."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lerobot_conformal.intervals import ChunkIntervals, ScoreGroup, UncertaintySpec, conformal_quantile

GROUPS = [ScoreGroup("position", [0, 1, 2], "norm"), ScoreGroup("gripper", [3], "signed")]


def test_interval_contains_prediction_and_widens_or_narrows():
    rng = np.random.default_rng(0)
    ci = ChunkIntervals(4, 5, GROUPS, alpha=0.1, lr=0.1, window=None)
    ci.set_q0(signed=np.full(ci.signed.shape, 0.2), norm=np.full(ci.norm.shape, 0.2))
    chunk = rng.normal(size=(5, 4))
    start = ci.interval(chunk)
    assert np.all(start.lo <= chunk) and np.all(chunk <= start.hi)
    # Labels far from the prediction (a shifted expert) widen; labels equal to it narrow.
    for step in range(20):
        ci.record(step, chunk)
        ci.observe(step, chunk[0] + 1.0, p=1.0)
    wide = ci.interval(chunk)
    assert np.all(wide.width[0] > start.width[0])
    for step in range(20, 60):
        ci.record(step, chunk)
        ci.observe(step, chunk[0], p=1.0)
    narrow = ci.interval(chunk)
    assert np.all(narrow.width[0] < wide.width[0])
    assert np.all(narrow.lo <= chunk) and np.all(chunk <= narrow.hi)


def test_label_updates_each_horizon_from_the_chunk_predicted_h_steps_earlier():
    alpha, lr = 0.2, 0.5
    ci = ChunkIntervals(2, 3, alpha=alpha, lr=lr, window=None)  # dims 0, 1 signed
    chunks = {
        0: np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]]),
        1: np.array([[9.0, 9.0], [5.0, -5.0], [9.0, 9.0]]),
    }
    for step, chunk in chunks.items():
        ci.record(step, chunk)
    label = np.array([3.0, 0.0])  # the expert's action at step 2
    result = ci.observe(2, label, p=0.5)
    # Step 2 is horizon 2 of the chunk from step 0 and horizon 1 of the chunk from step 1.
    assert sorted(result["horizons"].tolist()) == [1, 2]
    q = ci.signed.q  # (H, dims, [hi, lo])
    step = lr / 0.5
    # horizon 2, from chunk 0: prediction (2, 2); residual (1, -2)
    np.testing.assert_allclose(q[2, :, 0], [step * (1 - alpha / 2), step * (0 - alpha / 2)])
    np.testing.assert_allclose(q[2, :, 1], [step * (0 - alpha / 2), step * (1 - alpha / 2)])
    # horizon 1, from chunk 1: prediction (5, -5); residual (-2, 5)
    np.testing.assert_allclose(q[1, :, 0], [step * (0 - alpha / 2), step * (1 - alpha / 2)])
    np.testing.assert_allclose(q[1, :, 1], [step * (1 - alpha / 2), step * (0 - alpha / 2)])
    # horizon 0 had no prediction for step 2: untouched and not counted as a step.
    np.testing.assert_array_equal(q[0], 0.0)
    assert ci.signed.steps_seen[0].sum() == 0 and ci.signed.steps_seen[1].min() == 1


def test_unlabelled_steps_count_but_do_not_move_q():
    ci = ChunkIntervals(2, 2, lr=0.5, window=None)
    ci.record(0, np.zeros((2, 2)))
    ci.observe(0, None, p=0.3)
    np.testing.assert_array_equal(ci.signed.q, 0.0)
    assert ci.signed.steps_seen[0].min() == 1 and ci.signed.labels_seen.sum() == 0


def test_norm_group_is_a_ball():
    ci = ChunkIntervals(4, 1, GROUPS, lr=1.0, window=None)
    ci.set_q0(norm=np.array([[0.5]]), signed=np.array([[[0.1, 0.1]]]))
    chunk = np.zeros((1, 4))
    interval = ci.interval(chunk)
    assert interval.radius[0, 0] == pytest.approx(0.5)
    np.testing.assert_allclose(interval.hi[0, :3], 0.5)
    assert interval.width[0, 0] == pytest.approx(1.0)  # the ball's diameter
    assert ci.contains(interval, 0, np.array([0.28, 0.28, 0.28, 0.05]))  # norm 0.485
    # Inside the bounding box, outside the ball (norm 0.52): not covered.
    assert not ci.contains(interval, 0, np.array([0.3, 0.3, 0.3, 0.05]))
    assert not ci.contains(interval, 0, np.array([0.0, 0.0, 0.0, 0.2]))  # gripper outside


def test_normalised_scores_scale_the_interval():
    ci = ChunkIntervals(2, 1, lr=1.0, window=None)
    ci.set_q0(signed=np.full(ci.signed.shape, 0.5))
    chunk = np.zeros((1, 2))
    sigma = np.array([[1.0, 4.0]])
    interval = ci.interval(chunk, sigma=sigma)
    np.testing.assert_allclose(interval.hi[0], [0.5, 2.0])
    ci.record(0, chunk, sigma=sigma)
    ci.observe(0, np.array([1.0, 1.0]), p=1.0)  # normalised residuals 1.0 and 0.25
    q = ci.signed.q[0]
    assert q[0, 0] == pytest.approx(0.5 + (1 - 0.05)) and q[1, 0] == pytest.approx(0.5 - 0.05)


def test_calibrate_sets_split_conformal_quantiles():
    rng = np.random.default_rng(1)
    ci = ChunkIntervals(4, 3, GROUPS, alpha=0.2)
    preds = rng.normal(size=(200, 3, 4))
    targets = preds + rng.normal(scale=[0.1, 0.2, 0.3, 0.4], size=(200, 3, 4))
    valid = np.ones((200, 3), dtype=bool)
    valid[:50, 2] = False
    q0 = ci.calibrate(preds, targets, valid)
    residual = targets - preds
    n = 150
    rank = int(np.ceil((n + 1) * 0.8)) - 1
    expected_norm_h2 = np.sort(np.linalg.norm(residual[50:, 2, :3], axis=1))[rank]
    assert q0["norm"][2, 0] == pytest.approx(expected_norm_h2)
    rank_signed = int(np.ceil(201 * 0.9)) - 1
    assert q0["signed"][0, 0, 0] == pytest.approx(np.sort(residual[:, 0, 3])[rank_signed])
    assert q0["signed"][0, 0, 1] == pytest.approx(np.sort(-residual[:, 0, 3])[rank_signed])
    np.testing.assert_allclose(ci.norm.q, q0["norm"])
    assert conformal_quantile(np.arange(5.0)[:, None], 0.99)[0] == 4.0


def test_uncertainty_reads_the_chosen_groups():
    ci = ChunkIntervals(4, 4, GROUPS)
    ci.set_q0(norm=np.arange(4.0)[:, None], signed=np.full(ci.signed.shape, 10.0))
    interval = ci.interval(np.zeros((4, 4)))
    assert ci.uncertainty(interval, UncertaintySpec(["position"], 2, "mean")) == pytest.approx(1.0)
    assert ci.uncertainty(interval, UncertaintySpec(["position"], 4, "max")) == pytest.approx(6.0)
    assert ci.uncertainty(interval, UncertaintySpec(["gripper"], 1)) == pytest.approx(20.0)
    with pytest.raises(ValueError, match="unknown"):
        ci.uncertainty(interval, UncertaintySpec(["rotation"]))


def test_bad_input_raises_and_leaves_state_untouched():
    ci = ChunkIntervals(4, 3, GROUPS)
    ci.record(0, np.zeros((3, 4)))
    before = ci.state_dict()
    with pytest.raises(ValueError, match=r"label has shape \(3,\), expected \(4,\)"):
        ci.observe(0, np.zeros(3), p=1.0)
    with pytest.raises(ValueError, match="label has non-finite entries at 2=nan"):
        ci.observe(0, np.array([0.0, 0.0, np.nan, 0.0]), p=1.0)
    with pytest.raises(ValueError, match=r"p must be in \(0, 1\]"):
        ci.observe(0, np.zeros(4), p=0.0)
    with pytest.raises(ValueError, match="chunk has shape"):
        ci.record(1, np.zeros((3, 5)))
    with pytest.raises(ValueError, match="chunk has non-finite"):
        ci.interval(np.full((3, 4), np.inf))
    after = ci.state_dict()
    for key, value in before.items():
        np.testing.assert_array_equal(after[key], value)


@pytest.mark.parametrize(
    "groups, message",
    [
        ([ScoreGroup("a", [0, 1]), ScoreGroup("b", [1, 2, 3])], "in both"),
        ([ScoreGroup("a", [0, 1])], r"\[2, 3\] are in no score group"),
        ([ScoreGroup("a", [0, 1, 2, 4])], "outside"),
        ([ScoreGroup("a", [0, 1]), ScoreGroup("a", [2, 3])], "unique"),
    ],
)
def test_bad_groups_raise(groups, message):
    with pytest.raises(ValueError, match=message):
        ChunkIntervals(4, 2, groups)
    with pytest.raises(ValueError, match="kind"):
        ScoreGroup("x", [0], "cosine")


def test_state_dict_round_trip():
    rng = np.random.default_rng(5)
    a = ChunkIntervals(4, 3, GROUPS)
    for t in range(30):
        a.record(t, rng.normal(size=(3, 4)))
        a.observe(t, rng.normal(size=4) if t % 2 else None, p=0.5)
    b = ChunkIntervals(4, 3, GROUPS)
    b.load_state_dict(a.state_dict())
    chunk = rng.normal(size=(3, 4))
    np.testing.assert_array_equal(a.interval(chunk).lo, b.interval(chunk).lo)
    np.testing.assert_array_equal(a.interval(chunk).hi, b.interval(chunk).hi)


def test_uncertainty_from_quantiles_equals_uncertainty_of_the_interval():
    rng = np.random.default_rng(2)
    ci = ChunkIntervals(4, 6, GROUPS)
    ci.set_q0(signed=rng.uniform(-0.1, 1, ci.signed.shape), norm=rng.uniform(-0.1, 1, ci.norm.shape))
    chunk = rng.normal(size=(6, 4))
    for offset in range(6):
        for spec in (
            UncertaintySpec(None, 3, "mean"),
            UncertaintySpec(["position"], 2, "max"),
            UncertaintySpec(["gripper"], 6),
        ):
            interval = ci.interval(chunk[offset:], offset=offset)
            assert ci.uncertainty_at(offset, spec) == pytest.approx(ci.uncertainty(interval, spec))


@settings(max_examples=150, deadline=None)
@given(
    feedback=st.lists(
        st.tuples(
            st.sampled_from(["ok", "nan", "inf", "shape", "none"]),
            st.floats(-1e6, 1e6),
            st.one_of(st.floats(-0.5, 1.5), st.just(float("nan"))),
        ),
        min_size=1,
        max_size=30,
    )
)
def test_fuzzed_feedback_either_updates_finitely_or_raises_with_nothing_changed(feedback):
    """Any label (NaN, inf, wrong shape, huge) and any p: observe() raises before changing
    anything, or every tracker stays finite."""
    groups = [ScoreGroup("position", [0, 1], "norm"), ScoreGroup("yaw", [2], "signed")]
    intervals = ChunkIntervals(3, 4, groups, alpha=0.1, lr=0.05)
    rng = np.random.default_rng(0)
    for step, (kind, value, p) in enumerate(feedback):
        intervals.record(step, rng.normal(size=(4, 3)))
        label = {
            "ok": np.full(3, np.clip(value, -1e3, 1e3)),
            "nan": np.array([np.nan, 0.0, 0.0]),
            "inf": np.array([np.inf, 0.0, 0.0]),
            "shape": np.zeros(4),
            "none": None,
        }[kind]
        before = {k: np.array(v, copy=True) for k, v in intervals.state_dict().items()}
        try:
            intervals.observe(step, label, p)
        except ValueError:
            after = intervals.state_dict()
            assert all(np.array_equal(before[k], after[k], equal_nan=True) for k in before)
            continue
        assert kind in ("ok", "none") and 0 < p <= 1
        assert all(
            np.isfinite(np.asarray(v, dtype=float)).all()
            for k, v in intervals.state_dict().items()
            if k.endswith("q")
        )
