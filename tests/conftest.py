"""Shared fixtures: a small LeRobotDataset made here, and tiny ACT / Diffusion checkpoints
trained on it for a few steps with lerobot's own trainer (state only, CPU)."""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np
import pytest
import torch

torch.set_num_threads(1)

STATE_DIM, ENV_DIM, ACTION_DIM = 4, 3, 4
FPS = 10


def synthetic_episode(rng: np.random.Generator, length: int = 30):
    """A smooth reaching-like episode: the state moves toward a goal (env state) and the action
    is the velocity command that does it (learnable from state + env state)."""
    goal = rng.uniform(-1, 1, ENV_DIM)
    state = np.zeros(STATE_DIM)
    state[:3] = rng.uniform(-1, 1, 3)
    frames = []
    for _ in range(length):
        action = np.zeros(ACTION_DIM)
        action[:3] = np.clip(goal - state[:3], -0.3, 0.3)
        action[3] = np.tanh(np.linalg.norm(goal - state[:3]))
        frames.append((state.astype(np.float32).copy(), goal.astype(np.float32), action.astype(np.float32)))
        state[:3] += action[:3]
        state[3] = action[3]
    return frames


def make_synthetic_dataset(root, repo_id="test/synthetic", episodes=8, seed=0):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {
        "observation.state": {"dtype": "float32", "shape": (STATE_DIM,), "names": None},
        "observation.environment_state": {"dtype": "float32", "shape": (ENV_DIM,), "names": None},
        "action": {"dtype": "float32", "shape": (ACTION_DIM,), "names": None},
    }
    dataset = LeRobotDataset.create(repo_id, FPS, features=features, root=root, use_videos=False)
    rng = np.random.default_rng(seed)
    for _ in range(episodes):
        for state, goal, action in synthetic_episode(rng):
            dataset.add_frame(
                {
                    "observation.state": state,
                    "observation.environment_state": goal,
                    "action": action,
                    "task": "reach",
                }
            )
        dataset.save_episode()
    dataset.finalize()
    return dataset


@pytest.fixture(scope="session")
def synthetic_dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("data") / "synthetic"
    make_synthetic_dataset(root)
    return {"repo_id": "test/synthetic", "root": root}


def make_tiny_act_config(**overrides):
    from lerobot.policies.act.configuration_act import ACTConfig

    kwargs = dict(
        dim_model=32, n_heads=2, dim_feedforward=64, n_encoder_layers=1, n_decoder_layers=1, n_vae_encoder_layers=1,
        chunk_size=5, n_action_steps=5, use_vae=False, device="cpu", push_to_hub=False,
    )  # fmt: skip
    kwargs.update(overrides)
    return ACTConfig(**kwargs)


def make_tiny_diffusion_config(**overrides):
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

    kwargs = dict(
        n_obs_steps=2, horizon=8, n_action_steps=4, down_dims=(16, 32), kernel_size=3, n_groups=4,
        diffusion_step_embed_dim=16, num_train_timesteps=20, num_inference_steps=4, device="cpu",
        push_to_hub=False,
    )  # fmt: skip
    kwargs.update(overrides)
    return DiffusionConfig(**kwargs)


def _train_tiny(name, config, steps, synthetic_dataset, tmp_path_factory):
    from lerobot_conformal.training import train_policy

    return train_policy(
        dataset_repo_id=synthetic_dataset["repo_id"], dataset_root=synthetic_dataset["root"],
        output_dir=tmp_path_factory.mktemp(name) / "run", steps=steps, policy=config, batch_size=8,
    )  # fmt: skip


@pytest.fixture(scope="session")
def tiny_act_checkpoint(synthetic_dataset, tmp_path_factory):
    return _train_tiny("act", make_tiny_act_config(), 20, synthetic_dataset, tmp_path_factory)


@pytest.fixture(scope="session")
def tiny_diffusion_checkpoint(synthetic_dataset, tmp_path_factory):
    return _train_tiny("diffusion", make_tiny_diffusion_config(), 10, synthetic_dataset, tmp_path_factory)


def make_small_config(out, **overrides):
    """A deployment run small enough for the tests: tiny ACT, 2 rounds x 2 episodes, a
    sudden shift at episode 2, 2 autonomous evaluation episodes, recency-weighted fine-tune,
    a re-warm-start after it."""
    from lerobot_conformal.dagger.config import DaggerConfig, ExpertShift, PolicySource
    from lerobot_conformal.dagger.gates import ConformalGateConfig

    kwargs = dict(
        world="conformal_reach",
        shift=ExpertShift(kind="sudden", before="left", after="right", at_episode=2),
        policy=PolicySource(
            demos=8, calibration_demos=2, train_steps=60, chunk_size=5, n_action_steps=1, dim_model=32
        ),
        gate=ConformalGateConfig(p_h=0.2, handover_steps=1, tau=1.5),
        rounds=2,
        episodes_per_round=2,
        finetune_steps=5,
        finetune_recency=0.5,
        recalibration_every=2,  # the second episode of each round is held out ...
        recalibration_min_pairs=1,  # ... and re-warm-starts the trackers after the fine-tune
        eval_episodes=2,
        batch_size=8,
        output_dir=out,
        seed=3,
    )
    kwargs.update(overrides)
    return DaggerConfig(**kwargs)


@pytest.fixture(scope="session")
def small_run(tmp_path_factory):
    from lerobot_conformal.dagger.loop import run_dagger

    out = tmp_path_factory.mktemp("dagger") / "run"
    cfg = make_small_config(out, viz="save")
    report = run_dagger(cfg, progress=False)
    return cfg, report


@pytest.fixture
def read_rrd():
    """A reader: {entity path: [(step, {component: value})]} from an .rrd, via rerun's RrdReader."""
    import pyarrow as pa
    import rerun.experimental as rrx

    def read(path):
        entries: dict[str, list] = {}
        for chunk in rrx.RrdReader(str(path)).store().stream():
            batch: pa.RecordBatch = chunk.to_record_batch()
            names = batch.schema.names
            for row in range(batch.num_rows):
                values = {n: batch.column(n)[row].as_py() for n in names}
                entries.setdefault(chunk.entity_path, []).append(values)
        return entries

    return read


@pytest.fixture
def tiny_act_config():
    """A factory: a tiny CPU ACT config (keyword overrides)."""
    return make_tiny_act_config


@pytest.fixture
def small_config():
    """A factory: small_config(out, **overrides), a deployment run small enough for the tests."""
    return make_small_config
