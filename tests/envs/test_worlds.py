"""Worlds: the envs, their experts and strategies, shift schedules, expert demos."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from lerobot_conformal.demos import DemosConfig, record_demos
from lerobot_conformal.envs.reach import ConformalReachEnv
from lerobot_conformal.envs.shifts import ShiftSchedule
from lerobot_conformal.envs.worlds import get_world
from lerobot_conformal.recording import DatasetTarget


def rollout(world, env, expert, seed):
    obs, _ = world.reset(env, seed)
    positions, info = [], {}
    for _ in range(world.max_steps):
        positions.append(
            np.asarray(world.expert_observation(env, obs)["agent_pos"])[-3:]
            if world.name == "panda_pick"
            else obs["agent_pos"][:3].copy()
        )
        obs, _, terminated, truncated, info = env.step(expert.act(world.expert_observation(env, obs)))
        if terminated or truncated:
            break
    return np.array(positions), world.success(info)


@pytest.mark.parametrize("obs_type", ["state", "pixels_agent_pos"])
def test_reach_env_passes_gymnasium_checker(obs_type):
    env = ConformalReachEnv(obs_type=obs_type)
    check_env(env, skip_render_check=True)
    env.close()


def test_panda_pick_env_passes_gymnasium_checker():
    env = get_world("panda_pick").make_env(images=False)  # our wiring: seeds gym_hil's global RNG
    check_env(env, skip_render_check=True)
    env.close()


@pytest.mark.parametrize("world_name", ["conformal_reach", "panda_pick"])
def test_seeded_resets_are_identical(world_name):
    world = get_world(world_name)
    env = world.make_env(False)
    first, _ = world.reset(env, 11)
    world.reset(env, 12)
    again, _ = world.reset(env, 11)
    other, _ = world.reset(env, 12)
    for key in first:
        np.testing.assert_array_equal(first[key], again[key])
    assert not np.array_equal(first["environment_state"], other["environment_state"])
    env.close()


@pytest.mark.parametrize(
    "world_name, strategy",
    [("conformal_reach", s) for s in ("left", "right", "over")]
    + [("panda_pick", s) for s in ("top", "side", "high")],
)
def test_every_expert_strategy_solves_the_task(world_name, strategy):
    world = get_world(world_name)
    env = world.make_env(False)
    expert = world.make_expert(strategy)
    successes = sum(rollout(world, env, expert, seed)[1] for seed in range(50))
    env.close()
    assert successes >= 48, f"{world_name}/{strategy}: {successes}/50"


def test_reach_strategies_take_different_paths():
    world = get_world("conformal_reach")
    env = world.make_env(False)
    margin = 0.04  # metres, mean distance between time-aligned positions
    distances = {}
    for a, b in (("left", "right"), ("left", "over"), ("right", "over")):
        per_seed = []
        for seed in range(10):
            pa, _ = rollout(world, env, world.make_expert(a), seed)
            pb, _ = rollout(world, env, world.make_expert(b), seed)
            n = min(len(pa), len(pb))
            per_seed.append(np.linalg.norm(pa[:n] - pb[:n], axis=1).mean())
        distances[(a, b)] = float(np.mean(per_seed))
    env.close()
    print(distances)
    assert all(d > margin for d in distances.values()), distances


def test_panda_strategies_take_different_paths():
    world = get_world("panda_pick")
    env = world.make_env(False)
    pa, _ = rollout(world, env, world.make_expert("top"), 3)
    pb, _ = rollout(world, env, world.make_expert("side"), 3)
    env.close()
    n = min(len(pa), len(pb))
    assert np.linalg.norm(pa[:n] - pb[:n], axis=1).mean() > 0.01


def test_shift_schedules_give_the_intended_strategy():
    assert [ShiftSchedule("none", "left", "right").strategy(e) for e in range(4)] == ["left"] * 4
    sudden = ShiftSchedule("sudden", "left", "over", at_episode=3)
    assert [sudden.strategy(e) for e in range(6)] == ["left"] * 3 + ["over"] * 3
    gradual = ShiftSchedule("gradual", "left", "right", at_episode=10, duration=20, seed=1)
    assert gradual.probability_after(9) == 0.0 and gradual.probability_after(29) == 1.0
    assert gradual.probability_after(19) == pytest.approx(0.5)
    draws = [gradual.strategy(e) for e in range(200)]
    assert draws[:10] == ["left"] * 10 and draws[29:] == ["right"] * 171
    middle = draws[10:29]
    assert 0 < middle.count("right") < len(middle)
    assert draws == [
        ShiftSchedule("gradual", "left", "right", at_episode=10, duration=20, seed=1).strategy(e)
        for e in range(200)
    ]
    env_shift = ShiftSchedule("environment", "left", at_episode=2, layout_offset=[0.0, 0.1])
    assert env_shift.strategy(5) == "left" and env_shift.layout_offset_for(1) == (0.0, 0.0)
    assert env_shift.layout_offset_for(2) == (0.0, 0.1)
    world = get_world("conformal_reach")
    env = world.make_env(False)
    before, _ = world.reset(env, 4, env_shift.layout_offset_for(1))
    after, _ = world.reset(env, 4, env_shift.layout_offset_for(2))
    assert after["environment_state"][1] == pytest.approx(before["environment_state"][1] + 0.1, abs=1e-5)
    env.close()


def test_bad_names_list_the_valid_ones():
    with pytest.raises(ValueError, match=r"unknown world 'moon'.*conformal_reach.*panda_pick"):
        get_world("moon")
    with pytest.raises(ValueError, match=r"unknown conformal_reach strategy 'under'.*left.*right.*over"):
        get_world("conformal_reach").make_expert("under")
    with pytest.raises(ValueError, match="unknown shift kind"):
        ShiftSchedule("sideways")
    expert = get_world("conformal_reach").make_expert("left")
    with pytest.raises(ValueError, match="valid strategies"):
        expert.strategy = "under"


def test_reach_actions_are_clipped_and_nan_raises():
    env = ConformalReachEnv()
    env.reset(seed=0)
    start = env.effector_pose
    env.step(np.array([50.0, 0.0, 0.0, 0.0]))  # clipped to one max_step
    assert env.effector_pose[0] - start[0] <= env.max_step + 1e-6
    with pytest.raises(ValueError, match="non-finite"):
        env.step(np.array([np.nan, 0.0, 0.0, 0.0]))
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(3))
    assert np.isfinite(env.data.qpos).all()


@pytest.mark.parametrize("images", [False, True])
def test_demos_dataset_reloads_with_the_right_features(tmp_path, images):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    cfg = DemosConfig(world="conformal_reach", strategy="right", episodes=3, images=images,
                      dataset=DatasetTarget(repo_id="test/demos", root=str(tmp_path / "demos")))  # fmt: skip
    result = record_demos(cfg, progress=False)
    assert result["episodes"] == 3
    dataset = LeRobotDataset("test/demos", root=tmp_path / "demos", video_backend="pyav")
    assert dataset.num_episodes == 3
    assert dataset.features["observation.state"]["shape"] == (4,)
    assert dataset.features["observation.environment_state"]["shape"] == (8,)
    assert dataset.features["action"]["shape"] == (4,)
    assert ("observation.images.overview" in dataset.features) == images
    frame = dataset[0]
    assert frame["task"] == get_world("conformal_reach").task
    if images:
        assert tuple(frame["observation.images.overview"].shape) == (3, 96, 96)


def test_tiny_act_trained_on_reach_demos_succeeds_sometimes_under_lerobot_eval(tmp_path, tiny_act_config):

    from lerobot_conformal.training import train_policy

    record_demos(
        DemosConfig(episodes=50, dataset=DatasetTarget(repo_id="test/reach50", root=str(tmp_path / "demos"))),
        progress=False,
    )
    checkpoint = train_policy(
        dataset_repo_id="test/reach50", dataset_root=tmp_path / "demos", output_dir=tmp_path / "train", steps=400,
        policy=tiny_act_config(dim_model=64, dim_feedforward=128, chunk_size=10, n_action_steps=10), batch_size=32,
    )  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1", "MUJOCO_GL": "egl"}
    lerobot_eval = Path(sys.executable).parent / "lerobot-eval"
    command = [
        str(lerobot_eval), f"--policy.path={checkpoint}", "--env.type=conformal_reach", "--eval.n_episodes=10",
        "--eval.batch_size=1", f"--output_dir={tmp_path / 'eval'}", "--policy.device=cpu",
    ]  # fmt: skip
    result = subprocess.run(command, env=env, capture_output=True, text=True, timeout=900, cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    info = json.loads(next((tmp_path / "eval").rglob("eval_info.json")).read_text())
    success = info["overall"]["pc_success"] if "overall" in info else info["aggregated"]["pc_success"]
    print("lerobot-eval success %", success)
    assert success > 0
