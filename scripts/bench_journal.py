"""What durability costs per episode: writing one 100-step deployment episode to the episode
journal (pickled, fsynced, renamed into place), state only and with a 96x96 camera.

    OMP_NUM_THREADS=1 python scripts/bench_journal.py
"""

from __future__ import annotations

import tempfile
import time

import numpy as np

from lerobot_conformal.recording import EpisodeJournal


def episode(images: bool, steps: int = 100) -> list[dict]:
    frame = {"observation.state": np.zeros(4, np.float32), "observation.environment_state": np.zeros(8, np.float32),
             "action": np.zeros(4, np.float32), "policy_action": np.zeros(4, np.float32),
             "interval_lo": np.zeros(4, np.float32), "interval_hi": np.zeros(4, np.float32),
             "uncertainty": np.zeros(1, np.float32), "task": "reach"}  # fmt: skip
    if images:
        frame["observation.images.overview"] = np.zeros((96, 96, 3), np.uint8)
    return [dict(frame) for _ in range(steps)]


def main() -> None:
    with tempfile.TemporaryDirectory() as directory:
        journal = EpisodeJournal(directory)
        for name, images in (("state only", False), ("96x96 camera", True)):
            frames, times = episode(images), []
            for k in range(20):
                start = time.perf_counter()
                journal.write(k, frames, {"episode": k})
                times.append(time.perf_counter() - start)
            print(f"{name}: {np.median(times) * 1e3:.2f} ms per 100-step episode (median of 20)")


if __name__ == "__main__":
    main()
