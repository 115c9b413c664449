"""Intervals a user can trust: labels that cannot be scored are refused with no state change,
settings the intervals cannot follow are refused up front, `covered` means what contains()
says, and normalised scores work outside select_action too."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lerobot_conformal.intervals import ChunkIntervals, ScoreGroup
from lerobot_conformal.policies.conformal import ConformalConfig, ConformalSettings


@pytest.mark.parametrize("groups", [None, [ScoreGroup("position", [0, 1], "norm"), ScoreGroup("yaw", [2], "signed")]],
                         ids=["signed", "norm+signed"])  # fmt: skip
def test_a_label_whose_residual_overflows_is_refused_and_changes_nothing(groups):
    intervals = ChunkIntervals(3, 4, groups)
    for t in range(3):
        intervals.record(t, np.zeros((4, 3)) + (-1e308 if t == 2 else 0.0))
    intervals.observe(0, np.zeros(3), 0.5)  # some state to keep
    before = {k: v.copy() for k, v in intervals.state_dict().items()}
    history = (intervals._history_pred.copy(), intervals._history_step.copy(), intervals._history_rows.copy())
    with pytest.raises(ValueError, match="cannot be scored.*horizon"):
        intervals.observe(2, np.array([1e308, 0.0, 0.0]), 0.5)  # finite label, infinite residual
    after = intervals.state_dict()
    assert all(np.array_equal(before[k], after[k]) for k in before)  # q, counters, windows
    assert all(
        np.array_equal(a, b)
        for a, b in zip(history, (intervals._history_pred, intervals._history_step, intervals._history_rows))
    )


def test_a_finite_label_whose_update_would_overflow_q_is_refused():
    """A huge but finite score at a tiny p: lr * B / p overflows; q must not become inf."""
    intervals = ChunkIntervals(1, 1)
    intervals.record(0, np.zeros((1, 1)))
    before = {k: v.copy() for k, v in intervals.state_dict().items()}
    with pytest.raises(ValueError, match="past the float range"):
        intervals.observe(0, np.array([5e306]), 1e-3)
    assert all(np.array_equal(before[k], v) for k, v in intervals.state_dict().items())
    intervals.observe(0, np.array([0.5]), 0.5)
    assert np.isfinite(intervals.signed.q).all()


def test_a_horizon_shorter_than_the_executed_steps_is_refused(tiny_act_config):
    base = tiny_act_config(chunk_size=5, n_action_steps=5)
    base.input_features, base.output_features = {}, {}
    with pytest.raises(ValueError, match="n_action_steps=5.*conformal.horizon >= 5"):
        ConformalConfig.from_base(base, conformal=ConformalSettings(horizon=3))
    ConformalConfig.from_base(base, conformal=ConformalSettings(horizon=5))  # enough


def test_act_temporal_ensembling_is_refused(tiny_act_config):
    base = tiny_act_config(chunk_size=5, n_action_steps=1, temporal_ensemble_coeff=0.01)
    with pytest.raises(ValueError, match="temporal_ensemble_coeff"):
        ConformalConfig.from_base(base)


def test_covered_agrees_with_contains_when_a_quantile_is_below_zero(
    tiny_act_checkpoint, observations, wrapped
):
    """q < 0 clamps the interval at the prediction; a label exactly there is inside it."""
    policy, pre, _ = wrapped(tiny_act_checkpoint, ConformalSettings(score_groups=[ScoreGroup("position", [0, 1, 2], "norm"),
                                                                                  ScoreGroup("gripper", [3], "signed")]))  # fmt: skip
    policy.intervals.set_q0(signed=-0.1, norm=-0.1)
    policy.reset()
    obs = next(observations(3, 1))
    policy.select_action(pre(obs))
    interval = policy.last_chunk_interval()
    label = interval.prediction[0].copy()
    assert policy.intervals.contains(interval, 0, label)
    assert policy.observe(label, 1.0)["covered"] is True
    policy.select_action(pre(obs))
    outside = policy.last_chunk_interval().prediction[0] + 0.05
    assert policy.observe(outside, 1.0)["covered"] is False


def test_normalised_scores_work_in_predict_action_chunk_outside_select_action(
    tiny_diffusion_checkpoint, load_bare, observations, wrapped
):
    """lerobot's offline mode (a batch of stacked observations, empty queues): the sample
    spread is drawn from the batch, and the chunk is still exactly the base's."""
    settings = ConformalSettings(spread="samples", spread_samples=4, q0=0.5, window=None)
    policy, pre, _ = wrapped(tiny_diffusion_checkpoint, settings)
    bare, config = load_bare(tiny_diffusion_checkpoint)
    policy.reset()
    bare.reset()
    frames = list(observations(5, config.n_obs_steps))
    stacked = {k: torch.stack([f[k][0] for f in frames])[None] for k in frames[0]}  # (1, n_obs, D)
    batch = {k: v for k, v in pre(stacked).items() if k in stacked}
    assert all(v.shape[:2] == (1, config.n_obs_steps) for v in batch.values())
    torch.manual_seed(0)
    ours = policy.predict_action_chunk(dict(batch))
    torch.manual_seed(0)
    theirs = bare.predict_action_chunk(dict(batch))
    assert torch.equal(ours, theirs)
    sigma = policy._run.sigma
    assert sigma is not None and sigma.max() > settings.spread_floor
    lo, hi = policy.last_interval
    assert np.all(hi >= lo)


def test_with_normalised_scores_contains_tests_the_trackers_own_region():
    """A norm group with sigma: the tracker covers ||r / sigma|| <= q (an ellipsoid). A label
    inside the ball of radius q * mean(sigma) but outside the ellipsoid is not covered, and
    the other way round."""
    intervals = ChunkIntervals(2, 1, [ScoreGroup("position", [0, 1], "norm")])
    intervals.set_q0(norm=np.array([[1.0]]))
    prediction = np.zeros((1, 2))
    sigma = np.array([[1.0, 0.1]])  # mean 0.55
    interval = intervals.interval(prediction, sigma=sigma)
    along_wide = np.array([0.9, 0.0])  # r / sigma = (0.9, 0): inside the ellipsoid, outside the 0.55 ball
    along_narrow = np.array([0.0, 0.3])  # (0, 3): outside the ellipsoid, inside the ball
    assert intervals.contains(interval, 0, along_wide)
    assert not intervals.contains(interval, 0, along_narrow)
    # ... and what observe() counts as an error agrees
    intervals.record(0, prediction, sigma=sigma)
    assert not intervals.observe(0, along_wide, 1.0)["norm_err"][0, 0]
    intervals.record(1, prediction, sigma=sigma)
    assert intervals.observe(1, along_narrow, 1.0)["norm_err"][0, 0]


def test_tau_scale_with_normalised_scores_is_refused(tmp_path):
    from lerobot_conformal.dagger.config import DaggerConfig, DeploymentConformal
    from lerobot_conformal.dagger.gates import ConformalGateConfig

    with pytest.raises(ValueError, match="tau_scale.*spread"):
        DaggerConfig(
            conformal=DeploymentConformal(spread="overlap"), recalibration_every=0, output_dir=tmp_path
        )
    DaggerConfig(
        conformal=DeploymentConformal(spread="overlap"),
        recalibration_every=0,
        gate=ConformalGateConfig(tau_scale=None),
        output_dir=tmp_path,
    )


def test_every_horizon_is_calibrated_as_issued_under_a_drifting_expert():
    """The interval issued at step t for step t + h must hold the label at t + h with
    probability 1 - alpha, for every h, though its label arrives h steps later (when q has
    moved). A drifting expert (AR(1) offset), labels at p = 0.1, 30 000 steps, a new chunk
    every step; judged on the trackers' own thresholds at every step (simulation knows
    every label)."""
    horizon, steps, alpha, p = 30, 30_000, 0.1, 0.1
    rng = np.random.default_rng(0)
    offset = np.zeros(steps)
    x = 0.0
    for t in range(steps):
        x = 0.999 * x + rng.normal(0, 0.05)
        offset[t] = x
    labels = offset + rng.normal(0, 0.1, steps)
    labelled = rng.random(steps) < p
    intervals = ChunkIntervals(1, horizon, alpha=alpha)
    miss = np.zeros((steps, horizon), dtype=bool)
    for t in range(steps):
        intervals.record(t, np.zeros((horizon, 1)))
        q = intervals.signed.q[:, 0]  # (H, 2): [hi, lo] as issued now, for steps t..t+H-1
        future = labels[t : t + horizon]
        k = len(future)
        miss[t, :k] = (future > q[:k, 0]) | (-future > q[:k, 1])
        intervals.observe(t, labels[t : t + 1] if labelled[t] else None, p)
    counted = steps - np.arange(horizon)  # steps whose target t + h lies inside the stream
    rate = miss.sum(axis=0) / counted
    assert np.all(np.abs(rate - alpha) <= 0.02), np.round(rate, 3)
