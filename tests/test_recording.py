"""Recording helpers and the lerobot 0.6.1 length-1 episode workaround."""

import numpy as np

from lerobot_conformal.lerobot_compat import patch_length_one_episode_stats


def test_one_frame_episodes_after_long_ones_save_and_reload(tmp_path):
    # Without the workaround lerobot 0.6.1 fails here with "Table schema does not match".
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    patch_length_one_episode_stats()
    features = {
        "observation.state": {"dtype": "float32", "shape": (2,), "names": None},
        "action": {"dtype": "float32", "shape": (2,), "names": None},
        "flag": {"dtype": "bool", "shape": (1,), "names": None},
    }
    dataset = LeRobotDataset.create("t/len1", 10, features=features, root=tmp_path / "d", use_videos=False)
    lengths = [30] * 10 + [1] * 12 + [4]
    for n in lengths:
        for i in range(n):
            dataset.add_frame({"observation.state": np.full(2, i, np.float32), "action": np.ones(2, np.float32),
                               "flag": np.array([i % 2 == 0]), "task": "x"})  # fmt: skip
        dataset.save_episode()
    dataset.finalize()
    reloaded = LeRobotDataset("t/len1", root=tmp_path / "d")
    assert reloaded.num_episodes == len(lengths) and reloaded.num_frames == sum(lengths)
    assert float(reloaded[300]["observation.state"][0]) == 0.0  # the first 1-frame episode
