"""Workarounds for lerobot 0.6.1 behaviour we depend on, in one place.

Length-1 episodes: lerobot computes the stats of an episode with fewer than 2 frames by a
different path (compute_stats._compute_basic_stats) that keeps integer dtypes for min/max
(frame_index, episode_index, int features), while longer episodes get float64. The episode
metadata is written in parquet batches, so a batch made only of 1-frame episodes has an
int64 schema that no longer matches the file's float64 one, and save_episode fails with
"Table schema does not match". Deployment produces such episodes (a one-step human
correction is a one-frame training segment), so we cast those stats to float64, which is
what every longer episode has. `count` stays an integer, as it always is.
"""

from __future__ import annotations

import numpy as np

_PATCHED = False
_FLOAT_KEYS = ("min", "max", "mean", "std", "q01", "q10", "q50", "q90", "q99")


def patch_length_one_episode_stats() -> None:
    """Idempotent: make lerobot's per-episode stats float64 for every frame count."""
    global _PATCHED
    if _PATCHED:
        return
    from lerobot.datasets import dataset_writer

    original = dataset_writer.compute_episode_stats

    def compute_episode_stats(*args, **kwargs):
        stats = original(*args, **kwargs)
        for feature_stats in stats.values():
            for key in _FLOAT_KEYS:
                value = feature_stats.get(key)
                if isinstance(value, np.ndarray) and not np.issubdtype(value.dtype, np.floating):
                    feature_stats[key] = value.astype(np.float64)
        return stats

    dataset_writer.compute_episode_stats = compute_episode_stats
    _PATCHED = True
