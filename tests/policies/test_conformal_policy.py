"""ConformalPolicy around tiny ACT and Diffusion checkpoints (state only, CPU)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from lerobot.configs import PreTrainedConfig
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.factory import make_pre_post_processors
from safetensors.torch import load_file

import lerobot_policy_conformal  # noqa: F401  (registers the conformal type)
from lerobot_conformal.intervals import ScoreGroup, conformal_quantile
from lerobot_conformal.policies.conformal import ConformalConfig, ConformalSettings
from lerobot_conformal.policies.conformal.modeling_conformal import ConformalPolicy
from lerobot_conformal.policies.conformal.wrapping import (
    CalibrationSource,
    PolicyPath,
    WrapConfig,
    wrap_checkpoint,
)

GROUPS = [ScoreGroup("position", [0, 1, 2], "norm"), ScoreGroup("gripper", [3], "signed")]


@pytest.mark.parametrize("kind, overrides", [("act", {}), ("act", {"n_action_steps": 1}), ("diffusion", {})])
def test_wrapped_actions_equal_unwrapped_exactly(kind, overrides, request, load_bare, observations, wrapped):
    checkpoint = request.getfixturevalue(f"tiny_{kind}_checkpoint")
    policy, pre, _ = wrapped(checkpoint, **overrides)
    bare, _ = load_bare(checkpoint, **overrides)
    for episode in range(2):
        policy.reset()
        bare.reset()
        torch.manual_seed(episode)  # Diffusion samples noise from torch's global RNG
        ours = [policy.select_action(pre(obs)) for obs in observations(episode, 13)]
        torch.manual_seed(episode)
        theirs = [bare.select_action(pre(obs)) for obs in observations(episode, 13)]
        for a, b in zip(ours, theirs, strict=True):
            assert torch.equal(a, b)
        # ... and an interval (real units) is there after every call.
        lo, hi = policy.last_interval
        assert lo.shape[-1] == 4 and np.all(lo <= hi)


def test_interval_contains_prediction_widens_and_narrows(tiny_act_checkpoint, observations, wrapped):
    settings = ConformalSettings(score_groups=GROUPS, lr=0.2, window=None, q0=0.05)
    policy, pre, post = wrapped(tiny_act_checkpoint, settings, n_action_steps=1)
    policy.reset()
    widths = []
    phases = [("shifted", 40), ("agreeing", 120)]
    stream = observations(3, sum(n for _, n in phases))
    for phase, n in phases:
        for _ in range(n):
            action = post(policy.select_action(pre(next(stream))))[0].numpy()
            np.testing.assert_allclose(policy.last_prediction[0], action, atol=1e-5)  # real units
            interval = policy.last_chunk_interval()
            assert np.all(interval.lo[0] <= action + 1e-6) and np.all(action <= interval.hi[0] + 1e-6)
            label = action + (0.5 if phase == "shifted" else 0.0)
            policy.observe(label, p=1.0)
        widths.append(policy.last_chunk_interval().width[0].copy())
    start = 2 * 0.05
    assert np.all(widths[0] > start)  # a shifted expert widened both groups
    assert np.all(widths[1] < widths[0])  # labels equal to the prediction narrowed them


def test_label_updates_each_horizon_from_the_prediction_made_h_steps_earlier(
    tiny_act_checkpoint, observations, wrapped
):
    alpha, lr = 0.2, 0.1
    settings = ConformalSettings(alpha=alpha, lr=lr, window=None)  # every dim a signed pair
    policy, pre, _ = wrapped(tiny_act_checkpoint, settings, n_action_steps=1)  # a new chunk each step
    policy.reset()
    H = policy.intervals.horizon
    expected = np.zeros((H, 4, 2))
    chunks = []
    rng = np.random.default_rng(0)
    issued = []  # the quantiles each chunk's interval was issued with (when it was predicted)
    for t, obs in enumerate(observations(5, 12)):
        policy.select_action(pre(obs))
        chunks.append(policy.last_chunk_interval().prediction.copy())  # rows are steps t, t+1, ...
        issued.append(expected.copy())
        label = rng.normal(size=4)
        p = 0.5
        result = policy.observe(label, p)
        assert sorted(result["horizons"].tolist()) == list(range(min(t + 1, H)))
        for h in range(min(t + 1, H)):
            residual = label - chunks[t - h][h]  # the chunk from step t - h predicted step t at row h
            for side, score in ((0, residual), (1, -residual)):
                err = score > issued[t - h][h, :, side]  # judged as issued, moving the current q
                expected[h, :, side] += lr / p * (err - alpha / 2)
        np.testing.assert_allclose(policy.intervals.signed.q, expected, atol=1e-12)


def test_queue_of_whole_chunks_verifies_one_horizon_per_step(tiny_act_checkpoint, observations, wrapped):
    policy, pre, _ = wrapped(tiny_act_checkpoint)  # chunk 5, n_action_steps 5
    policy.reset()
    seen = []
    for obs in observations(1, 10):
        policy.select_action(pre(obs))
        seen.append(policy.observe(np.zeros(4), 1.0)["horizons"].tolist())
    assert seen == [[0], [1], [2], [3], [4], [0], [1], [2], [3], [4]]


def test_diffusion_chunk_is_the_executed_slice(tiny_diffusion_checkpoint, observations, wrapped):
    policy, pre, post = wrapped(tiny_diffusion_checkpoint)
    policy.reset()
    torch.manual_seed(0)
    executed = []
    for obs in observations(2, 8):
        executed.append(post(policy.select_action(pre(obs)))[0].numpy())
        if len(executed) == 1:
            first_chunk = policy.last_chunk_interval().prediction.copy()
        policy.observe(None, 0.5)
    assert policy.intervals.horizon == 4  # n_action_steps
    np.testing.assert_allclose(first_chunk, np.stack(executed[:4]), atol=1e-5)


def test_save_load_round_trip_keeps_actions_intervals_and_iqt_state(
    tiny_act_checkpoint, tmp_path, observations, wrapped
):
    policy, pre, post = wrapped(tiny_act_checkpoint, ConformalSettings(score_groups=GROUPS), n_action_steps=1)
    policy.reset()
    for obs in observations(7, 20):
        action = post(policy.select_action(pre(obs)))[0].numpy()
        policy.observe(action + 0.2, p=0.4)
    policy.save_pretrained(tmp_path)
    loaded = ConformalPolicy.from_pretrained(tmp_path)
    for key, value in policy.intervals.state_dict().items():
        np.testing.assert_array_equal(loaded.intervals.state_dict()[key], value)
    policy.reset()
    loaded.reset()
    for obs in observations(8, 6):
        assert torch.equal(policy.select_action(pre(obs)), loaded.select_action(pre(obs)))
        np.testing.assert_array_equal(policy.last_interval[0], loaded.last_interval[0])
        np.testing.assert_array_equal(policy.last_interval[1], loaded.last_interval[1])
        np.testing.assert_array_equal(policy.last_uncertainty, loaded.last_uncertainty)


def test_bad_feedback_raises_and_leaves_trackers_untouched(tiny_act_checkpoint, observations, wrapped):
    policy, pre, _ = wrapped(tiny_act_checkpoint)
    policy.reset()
    with pytest.raises(ValueError, match="before any prediction"):
        policy.observe(np.zeros(4), 1.0)
    policy.select_action(pre(next(observations(0, 1))))
    before = policy.intervals.state_dict()
    with pytest.raises(ValueError, match=r"label has shape \(3,\)"):
        policy.observe(np.zeros(3), 1.0)
    with pytest.raises(ValueError, match="non-finite"):
        policy.observe(np.array([0.0, np.nan, 0.0, 0.0]), 1.0)
    for p in (0.0, 1.5, float("nan")):
        with pytest.raises(ValueError, match=r"p must be in \(0, 1\]"):
            policy.observe(np.zeros(4), p)
    for key, value in before.items():
        np.testing.assert_array_equal(policy.intervals.state_dict()[key], value)
    policy.observe(np.zeros(4), 1.0)
    with pytest.raises(ValueError, match="already observed"):
        policy.observe(np.zeros(4), 1.0)


def test_unknown_base_type_names_the_known_ones(tiny_act_checkpoint, tmp_path, wrapped):
    policy, _, _ = wrapped(tiny_act_checkpoint)
    policy.save_pretrained(tmp_path)
    config = json.loads((tmp_path / "config.json").read_text())
    config["base_type"] = "no_such_policy"
    (tmp_path / "config.json").write_text(json.dumps(config))
    # draccus wraps the config's error in its ParsingError; our message is its cause.
    with pytest.raises(Exception) as excinfo:
        PreTrainedConfig.from_pretrained(tmp_path)
    cause = excinfo.value if isinstance(excinfo.value, ValueError) else excinfo.value.__cause__
    assert "'no_such_policy' is not available" in str(cause) and "'act'" in str(cause)
    with pytest.raises(ValueError, match="needs a base policy"):
        ConformalConfig()


def test_wrap_with_calibration_sets_q0_to_held_out_residual_quantiles(
    tiny_act_checkpoint, synthetic_dataset, tmp_path, load_bare
):
    held_out = [6, 7]
    cfg = WrapConfig(
        policy=PolicyPath(str(tiny_act_checkpoint)),
        output_dir=tmp_path / "conformal",
        conformal=ConformalSettings(alpha=0.2, score_groups=GROUPS),
        calibration=CalibrationSource(
            repo_id=synthetic_dataset["repo_id"], root=str(synthetic_dataset["root"]), episodes=held_out
        ),
    )
    out, _, _ = wrap_checkpoint(cfg)
    saved = ConformalPolicy.from_pretrained(out)

    # Independently: run the bare ACT on each held-out frame, compare with the recorded actions.
    bare, config = load_bare(tiny_act_checkpoint)
    pre, post = make_pre_post_processors(config, pretrained_path=str(tiny_act_checkpoint))
    dataset = LeRobotDataset(synthetic_dataset["repo_id"], root=synthetic_dataset["root"])
    frames = dataset.hf_dataset.with_format("numpy")
    episode_index = np.asarray(frames["episode_index"])
    H = config.chunk_size
    norms = {h: [] for h in range(H)}
    gripper = {h: [] for h in range(H)}
    for episode in held_out:
        rows = np.flatnonzero(episode_index == episode)
        actions = np.asarray(frames["action"])[rows].astype(np.float64)
        states = np.asarray(frames["observation.state"])[rows]
        goals = np.asarray(frames["observation.environment_state"])[rows]
        for i in range(len(rows)):
            obs = {
                "observation.state": torch.tensor(states[i : i + 1]),
                "observation.environment_state": torch.tensor(goals[i : i + 1]),
            }
            with torch.no_grad():
                chunk = post(bare.predict_action_chunk(pre(obs)))[0].double().numpy()
            for h in range(H):
                if i + h < len(rows):
                    norms[h].append(np.linalg.norm(actions[i + h, :3] - chunk[h, :3]))
                    gripper[h].append(actions[i + h, 3] - chunk[h, 3])
    for h in range(H):
        expected_radius = conformal_quantile(np.array(norms[h])[:, None], 1 - 0.2)[0]
        expected_hi = conformal_quantile(np.array(gripper[h])[:, None], 1 - 0.1)[0]
        assert saved.intervals.norm.q0[h, 0] == pytest.approx(expected_radius, rel=1e-4, abs=1e-6)
        assert saved.intervals.signed.q0[h, 0, 0] == pytest.approx(expected_hi, rel=1e-4, abs=1e-6)
        assert saved.intervals.norm.q[h, 0] == pytest.approx(expected_radius, rel=1e-4, abs=1e-6)


def run_python(code: str, cwd: Path) -> str:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1"}
    result = subprocess.run(
        [sys.executable, "-c", code], cwd=cwd, env=env, capture_output=True, text=True, timeout=600
    )
    assert result.returncode == 0, result.stderr[-3000:]
    return result.stdout


def test_lerobot_discovers_the_plugin_in_a_fresh_process(tiny_act_checkpoint, synthetic_dataset, tmp_path):
    out, _, _ = wrap_checkpoint(
        WrapConfig(policy=PolicyPath(str(tiny_act_checkpoint)), output_dir=tmp_path / "c")
    )
    code = f"""
from lerobot.utils.import_utils import register_third_party_plugins
register_third_party_plugins()
from lerobot.configs import PreTrainedConfig
from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
from lerobot.policies.factory import get_policy_class, make_policy
cls = get_policy_class("conformal")
cfg = PreTrainedConfig.from_pretrained({str(out)!r})
cfg.pretrained_path = {str(out)!r}
meta = LeRobotDatasetMetadata({synthetic_dataset["repo_id"]!r}, root={str(synthetic_dataset["root"])!r})
policy = make_policy(cfg, ds_meta=meta)
print(cls.__name__, type(policy).__name__, policy.config.base_type)
"""
    assert run_python(code, tmp_path).split()[-3:] == ["ConformalPolicy", "ConformalPolicy", "act"]


def test_lerobot_train_fine_tunes_inside_the_wrapper(
    tiny_act_checkpoint, synthetic_dataset, tmp_path, observations, wrapped
):
    policy, pre, post = wrapped(tiny_act_checkpoint)
    policy.reset()
    for obs in observations(4, 12):
        action = post(policy.select_action(pre(obs)))[0].numpy()
        policy.observe(action + 0.3, 0.5)
    source = tmp_path / "conformal"
    policy.save_pretrained(source)
    pre.save_pretrained(source)
    post.save_pretrained(source)
    lerobot_train = Path(sys.executable).parent / "lerobot-train"
    command = [
        str(lerobot_train), f"--policy.path={source}", f"--dataset.repo_id={synthetic_dataset['repo_id']}",
        f"--dataset.root={synthetic_dataset['root']}", "--dataset.video_backend=pyav", "--steps=5", "--batch_size=4",
        "--num_workers=0", "--save_freq=5", "--log_freq=1", "--policy.push_to_hub=false", f"--output_dir={tmp_path / 'ft'}",
    ]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1"}
    result = subprocess.run(command, env=env, capture_output=True, text=True, timeout=900, cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    tuned = tmp_path / "ft" / "checkpoints" / "last" / "pretrained_model"
    assert json.loads((tuned / "config.json").read_text())["type"] == "conformal"
    before, after = load_file(source / "model.safetensors"), load_file(tuned / "model.safetensors")
    iqt_keys = [k for k in before if k.startswith("iqt_state.")]
    assert iqt_keys and all(torch.equal(before[k], after[k]) for k in iqt_keys)
    weight_keys = [k for k in before if k.startswith("base.")]
    assert any(not torch.equal(before[k], after[k]) for k in weight_keys)
    reloaded = ConformalPolicy.from_pretrained(tuned)
    np.testing.assert_array_equal(reloaded.intervals.signed.q, policy.intervals.signed.q)


@pytest.mark.parametrize(
    "kind, spread, overrides", [("diffusion", "samples", {}), ("act", "overlap", {"n_action_steps": 1})]
)
def test_normalised_scores_give_state_dependent_intervals(
    kind, spread, overrides, request, load_bare, observations, wrapped
):
    checkpoint = request.getfixturevalue(f"tiny_{kind}_checkpoint")
    settings = ConformalSettings(spread=spread, spread_samples=4, q0=0.5, window=None)
    policy, pre, _ = wrapped(checkpoint, settings, **overrides)
    bare, _ = load_bare(checkpoint, **overrides)
    policy.reset()
    bare.reset()
    torch.manual_seed(0)
    ours = [policy.select_action(pre(obs)) for obs in observations(9, 6)]
    torch.manual_seed(0)
    theirs = [bare.select_action(pre(obs)) for obs in observations(9, 6)]
    assert all(torch.equal(a, b) for a, b in zip(ours, theirs))  # still exactly the base's actions
    sigma = policy._run.sigma
    assert sigma.shape == policy._run.chunk[0].shape and np.all(sigma >= settings.spread_floor)
    assert sigma.max() > settings.spread_floor  # the spread is really measured
    interval = policy.last_chunk_interval()
    offset = policy._run.last_step - policy._run.chunk_step
    np.testing.assert_allclose(interval.hi - interval.prediction, 0.5 * sigma[offset:], rtol=1e-9)
    # The label equal to this step's prediction scores 0 at this horizon: its trackers go down.
    before = policy.intervals.signed.q[offset].copy()
    policy.observe(policy.last_prediction[0], 1.0)
    assert np.all(policy.intervals.signed.q[offset] < before)


def test_spread_needs_the_right_base(tiny_act_checkpoint, wrapped):
    with pytest.raises(ValueError, match="Diffusion"):
        wrapped(tiny_act_checkpoint, ConformalSettings(spread="samples"))
    with pytest.raises(ValueError, match="overlapping chunks"):
        wrapped(tiny_act_checkpoint, ConformalSettings(spread="overlap"))  # n_action_steps == chunk_size
    with pytest.raises(ValueError, match="spread"):
        ConformalSettings(spread="dropout")
