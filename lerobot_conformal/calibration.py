"""Split-conformal warm start: run a base policy on held-out dataset frames and collect
(prediction chunk, target chunk) pairs in real units, for ChunkIntervals.calibrate()."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.utils.constants import ACTION
from tqdm import tqdm


def dataset_batches(base_config, repo_id: str, root: str | Path | None, episodes: list[int] | None, batch_size: int = 32,
                    progress: bool = False) -> Iterator[tuple[dict, np.ndarray, np.ndarray, np.ndarray]]:  # fmt: skip
    """Batches of every frame of `episodes`, loaded as a policy of `base_config` sees them
    (its observation steps): (raw observation dict, target actions (B, H, D) from the current
    step on, their padding (B, H) bool, episode index (B,)). H is the policy's chunk."""
    fps = LeRobotDataset(repo_id, root=root, episodes=episodes, video_backend="pyav").meta.fps
    delta = {}
    if base_config.observation_delta_indices is not None:
        for key in base_config.input_features:
            delta[key] = [i / fps for i in base_config.observation_delta_indices]
    action_indices = list(base_config.action_delta_indices)
    delta[ACTION] = [i / fps for i in action_indices]
    dataset = LeRobotDataset(
        repo_id, root=root, episodes=episodes, delta_timestamps=delta, video_backend="pyav"
    )
    # The chunk predict_action_chunk returns starts at the current step: skip the past
    # actions that some policies (Diffusion, n_obs_steps > 1) are trained to predict too.
    start = -int(action_indices[0])
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch_size, shuffle=False, num_workers=0)
    obs_keys = list(base_config.input_features)
    for batch in tqdm(loader, desc="frames", unit="batch", disable=not progress):
        target = batch[ACTION][:, start:].numpy().astype(np.float64)
        pad = batch[f"{ACTION}_is_pad"][:, start:].numpy()
        yield {k: batch[k] for k in obs_keys}, target, pad, batch["episode_index"].numpy()


def calibration_pairs(policy, preprocessor, repo_id: str, root: str | Path | None, episodes: list[int] | None, batch_size: int = 32,
                      progress: bool = True):  # fmt: skip
    """For every frame of `episodes`, the chunk the ConformalPolicy's base predicts from that
    frame's observation and the dataset's actions for the same steps (real units).

    Returns (predictions, targets, valid): (N, H, D), (N, H, D), (N, H) bool, valid False
    where the target runs past the episode's end. H is the policy's tracked horizon.
    """
    horizon = policy.intervals.horizon
    predictions, targets, valid = [], [], []
    for observation, target, pad, _ in dataset_batches(
        policy.config.base, repo_id, root, episodes, batch_size, progress
    ):
        with torch.no_grad():
            policy.base.reset()  # offline mode: predict from the batch, not from queues
            chunk = policy.base.predict_action_chunk(preprocessor(observation))
        real = policy.to_real_units(chunk)[:, :horizon]
        rows = min(real.shape[1], target.shape[1], horizon)
        predictions.append(real[:, :rows])
        targets.append(target[:, :rows])
        valid.append(~pad[:, :rows])
    policy.base.reset()
    return np.concatenate(predictions), np.concatenate(targets), np.concatenate(valid)
