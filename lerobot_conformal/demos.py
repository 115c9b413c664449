"""Scripted-expert demos of a world, recorded into a LeRobotDataset (lerobot-conformal-demos).

Each demo is one episode (observation.state, observation.environment_state, optional camera
video, action, task). Failed expert episodes are dropped unless keep_failures; the seeds of
the kept ones are consecutive from `seed`, skipping failures.
"""

import logging
import shutil
import time
from dataclasses import dataclass, field

import numpy as np
from tqdm import tqdm

from lerobot_conformal.envs.worlds import get_world
from lerobot_conformal.recording import DatasetTarget, create_dataset, image_shape_of, make_frame, push

logger = logging.getLogger(__name__)


@dataclass
class DemosDataset(DatasetTarget):
    repo_id: str = "local/conformal_reach_demos"  # a class default: see dagger/config.py


@dataclass
class DemosConfig:
    world: str = "conformal_reach"
    strategy: str | None = None  # default: the world's first strategy
    episodes: int = 50
    images: bool = False
    seed: int = 0
    keep_failures: bool = False
    expert_speed: float | None = None  # conformal_reach only: scales the expert's commands
    # DART-style noise injection (Laskey et al. 2017): the executed action is the expert's
    # plus Gaussian noise of this std (action units) on the world's motion dims (not on a
    # gripper command), the recorded action the expert's own.
    # The demos then show how to recover from small deviations, the states a learned policy
    # reaches in closed loop. 0: plain demos.
    noise: float = 0.0
    dataset: DatasetTarget = field(default_factory=DemosDataset)


def record_demos(cfg: DemosConfig, progress: bool = True) -> dict:
    """Record the demos; returns {"root", "episodes", "attempts", "successes", "seconds"}."""
    world = get_world(cfg.world)
    params = {"speed": cfg.expert_speed} if cfg.expert_speed is not None else {}
    if params and world.name != "conformal_reach":
        raise ValueError("--expert_speed applies to conformal_reach only")
    expert = world.make_expert(cfg.strategy, **params)
    if cfg.episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {cfg.episodes}")
    if not cfg.noise >= 0:
        raise ValueError(f"--noise must be >= 0, got {cfg.noise}")
    noise_rng = np.random.default_rng([cfg.seed, 7])
    low, high = world.action_low, world.action_high
    noise_scale = np.zeros(world.action_dim)
    noise_scale[list(world.motion_dims)] = cfg.noise
    env = world.make_env(cfg.images)
    start = time.perf_counter()
    # Recorded under <root>.partial and moved to <root> once finalized: a killed recorder leaves
    # no unreadable dataset at <root> (LeRobot writes parquet footers only at finalize).
    root = cfg.dataset.resolved_root()
    if root.exists():
        raise FileExistsError(
            f"dataset root {root} already exists; choose another --dataset.root or remove it"
        )
    partial = root.with_name(root.name + ".partial")
    if partial.exists():
        logger.warning("removing %s, left by a recorder that did not finish", partial)
        shutil.rmtree(partial)
    target = DatasetTarget(**{**vars(cfg.dataset), "root": str(partial)})
    dataset = create_dataset(world, target, cfg.images, image_shape_of(world, env, cfg.images, cfg.seed))
    kept, attempts, successes = 0, 0, 0
    bar = tqdm(
        total=cfg.episodes, desc=f"demos {world.name}/{expert.strategy}", unit="ep", disable=not progress
    )
    try:
        seed = cfg.seed
        while kept < cfg.episodes:
            if attempts >= 3 * cfg.episodes + 10:
                raise RuntimeError(
                    f"the expert failed too often: {successes} successes in {attempts} attempts"
                )
            obs, _ = world.reset(env, seed)
            seed += 1
            attempts += 1
            info = {}
            for _ in range(world.max_steps):
                action = expert.act(world.expert_observation(env, obs))
                dataset.add_frame(make_frame(world, env, obs, action, cfg.images))
                executed = action
                if cfg.noise > 0:
                    executed = np.clip(
                        action + noise_rng.normal(0.0, 1.0, action.shape) * noise_scale, low, high
                    ).astype(np.float32)
                obs, _, terminated, truncated, info = env.step(executed)
                if terminated or truncated:
                    break
            success = world.success(info)
            successes += success
            if success or cfg.keep_failures:
                dataset.save_episode()
                kept += 1
                bar.update(1)
            else:
                dataset.clear_episode_buffer()
    except BaseException:
        # Interrupted or failed: what was saved stays readable, under <root>.partial only.
        bar.close()
        dataset.finalize()
        env.close()
        logger.warning(
            "demo recording stopped: the %d episodes saved are in %s (not moved to %s)", kept, partial, root
        )
        raise
    bar.close()
    dataset.finalize()
    env.close()
    partial.rename(root)  # complete: now it is the dataset
    if cfg.dataset.push_to_hub:  # from where it now lives
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        push(LeRobotDataset(cfg.dataset.repo_id, root=root, video_backend="pyav"), cfg.dataset)
    return {
        "root": str(cfg.dataset.resolved_root()),
        "episodes": kept,
        "attempts": attempts,
        "successes": successes,
        "seconds": time.perf_counter() - start,
    }


__all__ = ["DemosConfig", "DemosDataset", "record_demos"]
