"""Recording world episodes into LeRobotDataset v3 (lerobot's own dataset class).

One home for the frame layout shared by expert demos and deployment rounds: observation
state, environment state, optional camera images (stored as video), the executed action and
the task string, plus any extra per-frame features a caller adds (intervention flags,
intervals, ...).
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import dataclass
from enum import IntEnum
from pathlib import Path
from typing import Any

import numpy as np
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from tqdm import tqdm

from lerobot_conformal.envs.worlds import World
from lerobot_conformal.lerobot_compat import patch_length_one_episode_stats

# Every dataset our tools write (created or resumed) goes through lerobot's writer, which
# needs this fix for 1-frame episodes (see lerobot_compat.py): patch it once, here.
patch_length_one_episode_stats()

logger = logging.getLogger(__name__)


@dataclass
class DatasetTarget:
    """Where a recorded dataset goes (`--dataset.*` flags)."""

    repo_id: str = "local/conformal_demos"
    root: str | None = None  # default: outputs/datasets/<repo_id>
    push_to_hub: bool = False
    private: bool = False
    tags: list[str] | None = None

    def resolved_root(self) -> Path:
        return Path(self.root) if self.root else Path("outputs/datasets") / self.repo_id


def create_dataset(
    world: World,
    target: DatasetTarget,
    images: bool,
    image_shape: tuple[int, int, int] | None = None,
    extra_features: dict[str, dict] | None = None,
) -> LeRobotDataset:
    """A new, empty LeRobotDataset at the target's root for this world's frames."""
    root = target.resolved_root()
    if root.exists():
        raise FileExistsError(
            f"dataset root {root} already exists; choose another --dataset.root or remove it"
        )
    features = world.dataset_features(images, image_shape)
    features.update(extra_features or {})
    return LeRobotDataset.create(
        target.repo_id,
        world.fps,
        features=features,
        root=root,
        robot_type=world.robot_type,
        use_videos=images,
    )


def observation_frame(world: World, env, obs: dict[str, Any], images: bool) -> dict[str, np.ndarray]:
    """The observation part of a frame, under the dataset's (and the policy's) feature names."""
    state, env_state = world.state_observation(env, obs)
    frame = {"observation.state": state, "observation.environment_state": env_state}
    if images:
        for key, image in world.images(obs).items():
            frame[f"observation.images.{key}"] = image
    return frame


def make_frame(
    world: World, env, obs: dict[str, Any], action: np.ndarray, images: bool, extra: dict | None = None
) -> dict:
    """One dataset frame: the observation the action was taken in, the action, the task."""
    frame = observation_frame(world, env, obs, images)
    frame["action"] = np.asarray(action, dtype=np.float32)
    frame["task"] = world.task
    if extra:
        frame.update(extra)
    return frame


def policy_batch(observation: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    """A raw (unnormalised) policy input with a batch dim from an observation frame; images
    as float CHW in [0, 1], as LeRobotDataset gives them."""
    batch = {}
    for key, value in observation.items():
        tensor = torch.from_numpy(np.ascontiguousarray(value))
        if key.startswith("observation.images."):
            tensor = tensor.permute(2, 0, 1).float() / 255.0
        batch[key] = tensor.float().unsqueeze(0)
    return batch


def push(dataset: LeRobotDataset, target: DatasetTarget, retry_hint: str = "") -> None:
    """Push to the Hub when the target asks for it. A failed push changes nothing locally (the
    dataset is finalized before); the error says so and how to retry."""
    if not target.push_to_hub:
        return
    try:
        dataset.push_to_hub(tags=target.tags, private=target.private)
    except Exception as error:
        raise RuntimeError(
            f"pushing {target.repo_id} to the Hub failed ({type(error).__name__}: {error}); the local dataset in "
            f"{target.resolved_root()} is complete and unchanged. {retry_hint}"
        ) from error


def image_shape_of(world: World, env, images: bool, seed: int = 0) -> tuple[int, int, int] | None:
    """The camera image shape (H, W, C) of a world's env, from one reset."""
    if not images:
        return None
    obs, _ = world.reset(env, seed)
    first = next(iter(world.images(obs).values()))
    return tuple(int(s) for s in first.shape)


# ------------------------------------------------------------------ deployment episodes
class QuerySource(IntEnum):
    """Who labelled a deployment step (the dataset's `query_source` column)."""

    NONE = 0  # nobody: the robot acted on its own
    ROBOT = 1  # the robot asked (its gate's coin)
    HUMAN = 2  # the human stepped in on their own (the p_h coin)


def deployment_features(action_dim: int) -> dict[str, dict]:
    """Per-frame features of deployment episodes, beyond the world's observation/action."""
    vector = {"dtype": "float32", "shape": (action_dim,), "names": None}
    scalar = {"dtype": "float32", "shape": (1,), "names": None}
    flag = {"dtype": "bool", "shape": (1,), "names": None}
    return {
        "intervention": dict(flag),  # as lerobot's dagger strategy names it
        "policy_action": dict(vector),  # what the policy would have done (real units)
        "interval_lo": dict(vector),  # its interval for the executed step
        "interval_hi": dict(vector),
        "uncertainty": dict(scalar),  # u_t
        "query_source": {
            "dtype": "int64",
            "shape": (1,),
            "names": None,
        },  # a QuerySource: 0 none, 1 robot, 2 human
        "label_probability": dict(scalar),  # p_t
        "robot_query_probability": dict(scalar),  # p_r
        "covered": dict(flag),  # the expert's action lay in the interval (known at every step in sim)
        "episode_success": dict(flag),
    }


def intervened_segments(frames: list[dict]) -> list[list[dict]]:
    """Consecutive runs of intervened frames (each becomes one training episode, so action
    chunks never span a hand-back)."""
    segments, current = [], []
    for frame in frames:
        if bool(frame["intervention"][0]):
            current.append(frame)
        elif current:
            segments.append(current)
            current = []
    if current:
        segments.append(current)
    return segments


BASE_KEYS = ("action", "task")


def base_frame(frame: dict) -> dict:
    """The frame restricted to the world's base features (what the policy trains on)."""
    return {k: v for k, v in frame.items() if k.startswith("observation.") or k in BASE_KEYS}


def open_dataset(
    world: World, target: DatasetTarget, images: bool, image_shape, extra: dict | None, resume: bool
):
    """The dataset at the target: resumed when `resume` and it exists, else created."""
    if resume and target.resolved_root().exists():
        return LeRobotDataset.resume(target.repo_id, root=target.resolved_root())
    return create_dataset(world, target, images, image_shape, extra)


def copy_demos(source_repo_id: str, source_root: Path, episodes: list[int], dataset) -> int:
    """Copy base demos into the training dataset (same features), episode by episode."""
    demos = LeRobotDataset(source_repo_id, root=source_root, episodes=episodes, video_backend="pyav")
    keys = [k for k in dataset.features if k.startswith("observation.") or k == "action"]
    current, copied = None, 0
    for i in tqdm(range(len(demos)), desc="copy demos", unit="frame"):
        item = demos[i]
        episode = int(item["episode_index"])
        if current is not None and episode != current:
            dataset.save_episode()
            copied += 1
        current = episode
        frame = {"task": item["task"]}
        for key in keys:
            value = item[key]
            if key.startswith("observation.images."):  # CHW float in [0, 1] -> HWC uint8
                value = (value.permute(1, 2, 0).clamp(0, 1) * 255).round().to(torch.uint8)
            frame[key] = value.numpy()
        dataset.add_frame(frame)
    if current is not None:
        dataset.save_episode()
        copied += 1
    return copied


# ------------------------------------------------------------------ durability
class EpisodeJournal:
    """Every finished deployment episode's frames, one file each, written atomically right
    after the episode is saved. LeRobot v3 writes a dataset's parquet footers and episode
    metadata only at finalize, so a killed process (SIGKILL, OOM, power cut) leaves the
    dataset unreadable; the journal is what a resume rebuilds it from."""

    def __init__(self, directory: Path) -> None:
        self.directory = Path(directory)

    def path(self, index: int) -> Path:
        return self.directory / f"episode_{index:06d}.pkl"

    def write(self, index: int, frames: list[dict], summary: dict | None = None) -> None:
        import pickle

        self.directory.mkdir(parents=True, exist_ok=True)
        tmp = self.path(index).with_suffix(".tmp")
        with open(tmp, "wb") as f:
            pickle.dump({"frames": frames, "summary": summary}, f, protocol=pickle.HIGHEST_PROTOCOL)
            f.flush()
            os.fsync(f.fileno())
        tmp.replace(self.path(index))

    def read(self, index: int) -> list[dict]:
        """The episode's frames."""
        return self._load(index)["frames"]

    def summary(self, index: int) -> dict | None:
        """The episode's line of episodes.jsonl."""
        return self._load(index)["summary"]

    def _load(self, index: int) -> dict:
        import pickle

        with open(self.path(index), "rb") as f:
            return pickle.load(f)

    def indices(self) -> list[int]:
        return sorted(int(p.stem.split("_")[1]) for p in self.directory.glob("episode_*.pkl"))


def dataset_is_intact(root: Path, episodes: int) -> bool:
    """Whether the local dataset at `root` holds exactly `episodes` complete episodes, read
    from its own files only (never the Hub): info, every metadata and data parquet readable
    (footers written), the episode count and every video file present."""
    import pyarrow.parquet as pq

    root = Path(root)
    try:
        info = json.loads((root / "meta" / "info.json").read_text())
        meta_files = sorted((root / "meta" / "episodes").rglob("*.parquet"))
        rows = sum(pq.read_metadata(p).num_rows for p in meta_files)
        data_rows = sum(pq.read_metadata(p).num_rows for p in (root / "data").rglob("*.parquet"))
    except (OSError, ValueError, KeyError) as error:  # missing files, no footer, bad json
        logger.warning("dataset %s is not intact: %s", root, error)
        return False
    if rows != episodes or info.get("total_episodes") != episodes or data_rows != info.get("total_frames"):
        logger.warning(
            "dataset %s holds %d episodes (info: %s), expected %d",
            root,
            rows,
            info.get("total_episodes"),
            episodes,
        )
        return False
    videos = [k for k, f in info.get("features", {}).items() if f.get("dtype") == "video"]
    if videos and episodes and not any((root / "videos").rglob("*.mp4")):
        return False
    return True


def set_aside(root: Path) -> Path:
    """Move a broken dataset out of the way (kept beside, never deleted)."""
    root = Path(root)
    aside = root.with_name(f"{root.name}.broken-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}")
    root.rename(aside)
    logger.warning(
        "moved the unreadable dataset %s to %s; rebuilding it from the episode journal", root, aside
    )
    return aside
