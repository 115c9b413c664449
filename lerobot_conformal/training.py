"""Training and fine-tuning through lerobot's own trainer (`lerobot_train.train`).

Used to train base policies on demos and to fine-tune a ConformalPolicy between deployment
rounds. lerobot's trainer builds the dataset, processors, optimizer and scheduler from the
policy's presets, and writes checkpoints in its layout:
`<output_dir>/checkpoints/<step>/pretrained_model/`.
"""

from __future__ import annotations

import contextlib
import logging
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
import torch
from lerobot.configs import PreTrainedConfig
from lerobot.configs.default import DatasetConfig
from lerobot.configs.train import TrainPipelineConfig
from lerobot.datasets import EpisodeAwareSampler

logger = logging.getLogger(__name__)


class WeightedEpisodeSampler(EpisodeAwareSampler):
    """lerobot's EpisodeAwareSampler, but each epoch draws its frames with replacement, a
    frame's chance proportional to its episode's weight (an epoch keeps the same length).

    lerobot-train has no per-sample weights; `train_policy(episode_weights=...)` swaps this
    class in for the duration of one call (see `_weighted_sampling`)."""

    episode_weights: np.ndarray | None = None  # set by _weighted_sampling, per dataset episode

    def __init__(self, dataset_from_indices, dataset_to_indices, episode_indices_to_use=None, drop_n_first_frames=0,
                 drop_n_last_frames=0, **kwargs) -> None:  # fmt: skip
        super().__init__(dataset_from_indices, dataset_to_indices, episode_indices_to_use, drop_n_first_frames,
                         drop_n_last_frames, **kwargs)  # fmt: skip
        weights = self.episode_weights
        starts = np.asarray(dataset_from_indices, dtype=np.int64) + drop_n_first_frames
        lengths = np.asarray(dataset_to_indices, dtype=np.int64) - drop_n_last_frames - starts
        used = np.ones(len(starts), dtype=bool)
        if episode_indices_to_use is not None:
            used[:] = False
            used[np.asarray(episode_indices_to_use, dtype=np.int64)] = True
        used &= lengths > 0
        if weights is None or len(weights) != len(starts):
            raise ValueError(
                f"episode weights: {None if weights is None else len(weights)} for {len(starts)} episodes"
            )
        self._frame_weights = torch.from_numpy(
            np.repeat(np.asarray(weights, dtype=np.float64)[used], lengths[used])
        )

    def _iter_epoch(self, epoch: int, start: int) -> Iterator[int]:
        draws = torch.multinomial(
            self._frame_weights, self._num_frames, replacement=True, generator=self._epoch_generator(epoch)
        )
        for k in range(start, self._num_frames):
            yield self._frame_index(int(draws[k]))


@contextlib.contextmanager
def _weighted_sampling(episode_weights: Sequence[float] | None) -> Iterator[None]:
    """Within the block, lerobot's trainer samples frames by episode weight (None: as usual)."""
    if episode_weights is None:
        yield
        return
    weights = np.asarray(episode_weights, dtype=np.float64)
    if weights.ndim != 1 or not np.all(np.isfinite(weights)) or np.any(weights < 0) or not weights.sum() > 0:
        raise ValueError("episode weights must be finite, >= 0 and not all 0")
    import lerobot.scripts.lerobot_train as lerobot_train

    original = lerobot_train.EpisodeAwareSampler
    WeightedEpisodeSampler.episode_weights = weights
    lerobot_train.EpisodeAwareSampler = WeightedEpisodeSampler
    try:
        yield
    finally:
        lerobot_train.EpisodeAwareSampler = original
        WeightedEpisodeSampler.episode_weights = None


@contextlib.contextmanager
def _clean_argv() -> Iterator[None]:
    """lerobot's TrainPipelineConfig.validate() re-reads sys.argv for --policy.path and
    --config_path; our own CLI flags must not leak into it."""
    saved = sys.argv
    sys.argv = [saved[0] if saved else "lerobot-train"]
    try:
        yield
    finally:
        sys.argv = saved


def train_policy(
    *,
    dataset_repo_id: str,
    dataset_root: str | Path,
    output_dir: str | Path,
    steps: int,
    policy: PreTrainedConfig | None = None,
    pretrained_path: str | Path | None = None,
    batch_size: int = 8,
    seed: int = 1000,
    log_freq: int = 50,
    episodes: list[int] | None = None,
    num_workers: int = 1,
    episode_weights: Sequence[float] | None = None,
) -> Path:
    """Train `policy` (a fresh config) or fine-tune the checkpoint at `pretrained_path` on a
    local LeRobotDataset for `steps` steps; return the final `pretrained_model` directory.

    Fine-tuning restarts the optimizer and scheduler from the policy's presets (lerobot's
    behaviour). `output_dir` must not exist yet (lerobot refuses to overwrite a run).
    """
    if (policy is None) == (pretrained_path is None):
        raise ValueError("give exactly one of `policy` (train from scratch) or `pretrained_path` (fine-tune)")
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    if pretrained_path is not None:
        policy = PreTrainedConfig.from_pretrained(pretrained_path)
        policy.pretrained_path = Path(pretrained_path)
    policy.push_to_hub = False
    output_dir = Path(output_dir)
    cfg = TrainPipelineConfig(
        dataset=DatasetConfig(
            repo_id=dataset_repo_id, root=str(dataset_root), episodes=episodes, video_backend="pyav"
        ),
        policy=policy,
        output_dir=output_dir,
        steps=steps,
        batch_size=batch_size,
        num_workers=num_workers,  # one loader process: batches load while the other core trains
        # fork, not lerobot's default spawn: no re-import of __main__ in the worker (seconds
        # per run, and scripts without a main guard would break); our datasets are
        # state-only or decoded with PyAV, which forks fine.
        dataloader_multiprocessing_context="fork" if num_workers > 0 else None,
        seed=seed,
        log_freq=log_freq,
        save_freq=steps,
        save_checkpoint=True,
        env_eval_freq=0,
    )
    from lerobot.scripts.lerobot_train import train

    with _clean_argv(), _weighted_sampling(episode_weights):
        train(cfg)
    final = output_dir / "checkpoints" / "last" / "pretrained_model"
    if not final.exists():
        candidates = sorted((output_dir / "checkpoints").glob("*/pretrained_model"))
        if not candidates:
            raise RuntimeError(f"lerobot's trainer wrote no checkpoint under {output_dir}")
        final = candidates[-1]
    return final.resolve()
