"""The pieces that make the deployment loop pay off: autonomous evaluation, recency-weighted
fine-tuning, a refused threshold without calibration, replanning before the robot acts."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from lerobot_conformal.dagger.autonomy import EVAL_SEED_BASE, AutonomyEvaluator, path_distance
from lerobot_conformal.dagger.config import DaggerConfig, ExpertShift, PolicySource
from lerobot_conformal.dagger.gates import ConformalGateConfig, HumanGateConfig
from lerobot_conformal.dagger.loop import recency_weights
from lerobot_conformal.envs.worlds import get_world
from lerobot_conformal.training import WeightedEpisodeSampler, _weighted_sampling


def test_path_distance_is_symmetric_and_zero_on_the_same_path():
    a = np.cumsum(np.ones((20, 3)) * 0.01, axis=0)
    b = a + np.array([0.0, 0.05, 0.0])
    assert path_distance(a, a) == 0.0
    assert path_distance(a, b) == pytest.approx(path_distance(b, a))
    assert path_distance(a, b) == pytest.approx(0.05, rel=0.2)
    # the same route at another speed still matches
    assert path_distance(a, a[::2]) < 0.01 < path_distance(a, b)


@pytest.mark.parametrize("strategy", ["left", "right", "over"])
def test_each_expert_is_recognised_as_following_its_own_strategy(strategy):
    """A perturbed expert (DART-style noise on every executed step: another path, the same
    route) is matched to its own strategy from the same start."""
    world = get_world("conformal_reach")
    env = world.make_env(False)
    evaluator = AutonomyEvaluator(world, env, episodes=5, seed=0)
    expert = world.make_expert(strategy)
    rng = np.random.default_rng(1)
    try:
        for seed in evaluator.seeds:
            obs, _ = world.reset(env, seed)
            path = []
            for _ in range(world.max_steps):
                path.append(world.effector_position(world.state_observation(env, obs)[0]))
                action = expert.act(world.expert_observation(env, obs)) + rng.normal(0.0, 0.3, 4)
                obs, _, terminated, truncated, _ = env.step(np.clip(action, -1, 1).astype(np.float32))
                if terminated or truncated:
                    break
            path = np.array(path)
            assert (
                path_distance(path, evaluator.reference_path(strategy, seed, (0.0, 0.0))) > 0.002
            )  # not the same path
            assert evaluator.followed_strategy(path, seed, (0.0, 0.0)) == strategy
    finally:
        env.close()
    assert evaluator.seeds == [EVAL_SEED_BASE + i for i in range(5)]


def test_recency_weights_favour_recent_rounds():
    assert recency_weights([-1, -1, 0, 1], 4, 1, 1.0) is None  # uniform: lerobot's own sampler
    np.testing.assert_allclose(recency_weights([-1, -1, 0, 1], 4, 1, 0.5), [0.25, 0.25, 0.5, 1.0])
    # episodes the state does not know yet count as the current round
    np.testing.assert_allclose(recency_weights([-1], 3, 2, 0.5), [0.125, 1.0, 1.0])


def test_weighted_sampler_draws_frames_by_episode_weight():
    starts, ends = [0, 10, 20], [10, 20, 30]
    WeightedEpisodeSampler.episode_weights = np.array([0.0, 1.0, 3.0])
    try:
        sampler = WeightedEpisodeSampler(starts, ends, shuffle=True, seed=0)
    finally:
        WeightedEpisodeSampler.episode_weights = None
    draws = np.array([i for _ in range(40) for i in sampler])  # 40 epochs of 30 frames
    assert len(sampler) == 30
    episode = draws // 10
    assert not np.any(episode == 0)
    assert np.mean(episode == 2) == pytest.approx(0.75, abs=0.05)


def test_weighted_sampling_swaps_lerobots_sampler_only_inside_the_block():
    import lerobot.scripts.lerobot_train as lerobot_train

    original = lerobot_train.EpisodeAwareSampler
    with pytest.raises(RuntimeError):
        with _weighted_sampling([1.0, 2.0]):
            assert lerobot_train.EpisodeAwareSampler is WeightedEpisodeSampler
            raise RuntimeError("training failed")
    assert lerobot_train.EpisodeAwareSampler is original
    assert WeightedEpisodeSampler.episode_weights is None
    with pytest.raises(ValueError, match="weights"):
        with _weighted_sampling([0.0, 0.0]):
            pass


def test_tau_scale_without_a_warm_start_is_refused_before_anything_is_written(tmp_path, tiny_act_checkpoint):
    from lerobot_conformal.dagger.loop import run_dagger

    with pytest.raises(ValueError, match="calibration_demos"):
        DaggerConfig(policy=PolicySource(calibration_demos=0), output_dir=tmp_path / "x")
    # with an explicit tau, or a gate that has no threshold, it is accepted
    DaggerConfig(
        policy=PolicySource(calibration_demos=0),
        gate=ConformalGateConfig(tau_scale=None),
        output_dir=tmp_path / "x",
    )
    DaggerConfig(policy=PolicySource(calibration_demos=0), gate=HumanGateConfig(), output_dir=tmp_path / "x")
    # a plain ACT checkpoint is wrapped without calibration data: refused up front
    cfg = DaggerConfig(policy=PolicySource(path=str(tiny_act_checkpoint)), output_dir=tmp_path / "y")
    with pytest.raises(ValueError, match="lerobot-conformal-wrap"):
        run_dagger(cfg, progress=False)
    assert not (tmp_path / "y").exists()


def test_each_round_is_scored_against_its_own_expert():
    cfg = DaggerConfig(
        shift=ExpertShift(kind="sudden", before="left", after="right", at_episode=20),
        rounds=4,
        episodes_per_round=10,
    )
    assert [cfg.regime(r)[0] for r in range(5)] == ["left", "left", "right", "right", "right"]
    env_shift = DaggerConfig(
        shift=ExpertShift(kind="environment", at_episode=10), rounds=2, episodes_per_round=10
    )
    assert env_shift.regime(0) == ("left", (0.0, 0.0)) and env_shift.regime(2)[1] != (0.0, 0.0)


def test_the_policy_replans_before_acting_once_the_expert_has_acted(small_run, tmp_path):
    """With queued actions (n_action_steps > 1), a label hands control to the expert; at the
    next step the policy must drop its queue before it predicts, whoever then acts."""
    from lerobot_conformal.dagger.bootstrap import load_policy
    from lerobot_conformal.dagger.episode import EpisodeContext, run_episode
    from lerobot_conformal.dagger.gates import GateSetup, make_gate

    cfg, _ = small_run
    policy, pre, post = load_policy(cfg.output_dir / "checkpoints" / "initial")
    policy.base.config.n_action_steps = 3  # queue three actions per chunk
    events: list[str] = []
    chunk_steps: list[int] = []  # the step the current chunk was predicted at, after each select
    select, replan = policy.select_action, policy.replan

    def logged_select(batch):
        events.append("select")
        action = select(batch)
        chunk_steps.append(policy._run.chunk_step)
        return action

    policy.select_action = logged_select
    policy.replan = lambda: (events.append("replan"), replan())[1]
    world = get_world(cfg.world)
    env = world.make_env(False)
    try:
        gate = make_gate(cfg.gate)
        gate.prepare(
            GateSetup(
                policy=policy, preprocessor=pre, directory=tmp_path, seed=0, batch_size=8, finetune_steps=0
            )
        )
        result = run_episode(
            EpisodeContext(policy, pre, post, world, env, world.make_expert("left"), gate, cfg), 0
        )
    finally:
        env.close()
    labelled = np.array(result.sources) > 0
    assert labelled.any() and (~labelled).any()
    # split the event log per step: each step has exactly one select, maybe a replan before it
    per_step, current = [], []
    for event in events:
        current.append(event)
        if event == "select":
            per_step.append(current)
            current = []
    assert len(per_step) == result.steps
    for t in range(1, result.steps):
        assert per_step[t] == (["replan", "select"] if labelled[t - 1] else ["select"]), t
        if labelled[t - 1]:
            assert chunk_steps[t] == t, t  # a chunk planned from this step's state, not a queued one
    # and the queue does work: without a label before it, some step executes a queued action
    assert any(chunk_steps[t] < t for t in range(1, result.steps) if not labelled[t - 1])


def test_metrics_carry_autonomy_and_per_group_coverage(small_run):
    cfg, report = small_run
    metrics = json.loads((cfg.output_dir / "metrics.json").read_text())
    for m in metrics["rounds"]:
        a = m["autonomous"]
        assert a["episodes"] == cfg.eval_episodes and 0 <= a["success_rate"] <= 1 and a["action_error"] > 0
        assert a["strategy"] == cfg.regime(m["round"])[0]
    assert metrics["final_autonomous"]["strategy"] == "right"
    coverage = metrics["group_coverage"]
    assert set(coverage) == {"position", "dim3"}
    labels = sum(m["labels"] for m in metrics["rounds"])
    for c in coverage.values():
        assert 0 <= c["all_steps"] <= 1 and (c["labelled"] is None) == (labels == 0)
    # the joint all-step coverage cannot exceed any group's
    steps = sum(m["steps"] for m in metrics["rounds"])
    joint = sum(m["coverage"] * m["steps"] for m in metrics["rounds"]) / steps
    assert all(joint <= c["all_steps"] + 1e-9 for c in coverage.values())
    assert "Autonomous" in (cfg.output_dir / "report.md").read_text()


def test_weighted_training_fits_the_heavier_episode_better(tmp_path, synthetic_dataset, tiny_act_config):
    """Training with all weight on one episode fits it better than uniform weights do."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.act.modeling_act import ACTPolicy
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_conformal.training import train_policy

    dataset = LeRobotDataset(synthetic_dataset["repo_id"], root=synthetic_dataset["root"])
    end = int(dataset.meta.episodes["dataset_to_index"][0])
    frames = [dataset[i] for i in range(end)]
    observation = {
        k: torch.stack([f[k] for f in frames]) for k in ("observation.state", "observation.environment_state")
    }
    target = torch.stack([f["action"] for f in frames]).numpy()
    weights = np.zeros(dataset.meta.total_episodes)
    weights[0] = 1.0
    errors = {}
    for name, w in (("uniform", None), ("episode0", weights)):
        checkpoint = train_policy(
            dataset_repo_id=synthetic_dataset["repo_id"], dataset_root=synthetic_dataset["root"],
            output_dir=tmp_path / name, steps=80, policy=tiny_act_config(optimizer_lr=1e-3), batch_size=8, seed=1,
            episode_weights=w, num_workers=0,
        )  # fmt: skip
        policy = ACTPolicy.from_pretrained(checkpoint)
        pre, post = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
        policy.eval()
        with torch.no_grad():
            action = post(policy.predict_action_chunk(pre(dict(observation)))[:, 0]).numpy()
        errors[name] = float(np.abs(action - target).mean())
    assert errors["episode0"] < 0.8 * errors["uniform"], errors


def test_recalibrate_moves_every_tracker_or_none_and_keeps_the_counters():
    from lerobot_conformal.intervals import ChunkIntervals, ScoreGroup

    intervals = ChunkIntervals(
        2, 3, [ScoreGroup("position", [0], "norm"), ScoreGroup("yaw", [1], "signed")], alpha=0.1
    )
    intervals.set_q0(signed=np.full((3, 1, 2), 5.0), norm=np.full((3, 1), 5.0))
    intervals.record(0, np.zeros((3, 2)))
    intervals.observe(0, np.array([0.1, 0.1]), 1.0)  # one label: counters move
    labels_before = intervals.norm.labels_seen.copy()
    rng = np.random.default_rng(0)
    n = 200
    predictions = np.zeros((n, 3, 2))
    targets = rng.normal(0.0, 0.1, (n, 3, 2))
    valid = np.ones((n, 3), dtype=bool)
    valid[10:, 2] = False  # horizon 2: only 10 pairs
    q_before, signed_before = intervals.norm.q.copy(), intervals.signed.q.copy()
    assert intervals.recalibrate(predictions, targets, valid, min_count=20) is False
    np.testing.assert_array_equal(intervals.norm.q, q_before)  # all or nothing: nothing
    np.testing.assert_array_equal(intervals.signed.q, signed_before)
    assert intervals.recalibrate(predictions, targets, valid, min_count=10) is True
    q = intervals.norm.q
    assert np.all(q < 1.0)  # the residuals are ~0.1, not 5
    expected = np.sort(np.abs(targets[:, 0, 0]))[int(np.ceil((n + 1) * 0.9)) - 1]
    assert q[0, 0] == pytest.approx(expected)
    np.testing.assert_array_equal(intervals.norm.labels_seen, labels_before)  # counters kept
    np.testing.assert_array_equal(intervals.norm.q0, np.full((3, 1), 5.0))  # the warm start too
    with pytest.raises(ValueError, match="shapes"):
        intervals.recalibrate(predictions[:, :2], targets, valid)


def test_fine_tune_weights_zero_the_held_out_segments_of_the_round():
    from lerobot_conformal.dagger.loop import finetune_weights
    from lerobot_conformal.dagger.state import RunState

    state = RunState(
        "conformal_reach", "conformal", "live", train_rounds=[-1, -1, 0, 0, 1], heldout={"0": [3]}
    )
    np.testing.assert_allclose(finetune_weights(state, 5, 0, 1.0), [1, 1, 1, 0, 1])
    assert finetune_weights(state, 5, 1, 1.0) is None  # round 1 held nothing out: uniform
    np.testing.assert_allclose(finetune_weights(state, 5, 0, 0.5), [0.5, 0.5, 1, 0, 1])  # no negative age


def test_set_q_with_a_window_scale_restarts_the_step_scale():
    from lerobot_conformal.iqt import IntermittentQuantileTracker

    tracker = IntermittentQuantileTracker(0.1, 0.1, shape=(2,), window=5)
    tracker.update(np.array([100.0, 100.0]), 1.0)  # a huge score fills both windows
    tracker.set_q(np.array([1.0, 1.0]), where=np.array([True, False]), window_scale=np.array([2.0, 2.0]))
    q = tracker.q
    assert q[0] == 1.0 and q[1] != 1.0
    tracker.update(np.array([0.0, 0.0]), 1.0)  # covered: q moves down by lr * B * alpha
    after = tracker.q
    assert after[0] == pytest.approx(1.0 - 0.1 * 2.0 * 0.1)  # B = the new scale, not 100
    assert q[1] - after[1] == pytest.approx(0.1 * 100.0 * 0.1)  # the other kept its window


def test_runs_with_a_cache_dir_share_one_base(tmp_path, monkeypatch, small_config):
    """The second run with the same base settings trains nothing and starts from the very
    same weights; a different base setting gets its own entry."""
    from safetensors.torch import load_file

    from lerobot_conformal.dagger import loop

    policy = dict(
        demos=4,
        calibration_demos=2,
        train_steps=10,
        chunk_size=5,
        n_action_steps=1,
        dim_model=32,
        cache_dir=str(tmp_path / "cache"),
    )
    short = dict(rounds=1, episodes_per_round=1, finetune_steps=0, eval_episodes=0)
    loop.run_dagger(small_config(tmp_path / "a", policy=PolicySource(**policy), **short), progress=False)
    from lerobot_conformal.dagger import bootstrap

    monkeypatch.setattr(
        bootstrap, "train_policy", lambda **kw: pytest.fail("the cached base was trained again")
    )
    loop.run_dagger(
        small_config(
            tmp_path / "b",
            policy=PolicySource(**policy),
            gate=ConformalGateConfig(p_h=0.5, tau_scale=None),
            **short,
        ),
        progress=False,
    )
    weights = [
        load_file(tmp_path / run / "checkpoints" / "initial" / "model.safetensors") for run in ("a", "b")
    ]
    assert all(torch.equal(weights[0][k], weights[1][k]) for k in weights[0] if k.startswith("base."))
    entries = sorted(p.name for p in (tmp_path / "cache").iterdir())
    assert len(entries) == 1 and (tmp_path / "cache" / entries[0] / "base").is_dir()
    monkeypatch.undo()
    loop.run_dagger(
        small_config(tmp_path / "c", policy=PolicySource(**{**policy, "train_steps": 11}), **short),
        progress=False,
    )
    assert len(list((tmp_path / "cache").iterdir())) == 2
