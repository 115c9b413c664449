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


def small_dataset(root, episodes=2, finalize=True):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {
        "observation.state": {"dtype": "float32", "shape": (2,), "names": None},
        "action": {"dtype": "float32", "shape": (2,), "names": None},
    }
    dataset = LeRobotDataset.create("t/intact", 10, features=features, root=root, use_videos=False)
    for _ in range(episodes):
        for i in range(5):
            dataset.add_frame(
                {
                    "observation.state": np.full(2, i, np.float32),
                    "action": np.ones(2, np.float32),
                    "task": "x",
                }
            )
        dataset.save_episode()
    if finalize:
        dataset.finalize()
    return dataset


def test_intact_datasets_are_told_from_hand_broken_ones(tmp_path):
    """What a resume checks before it trusts a dataset: every case a killed writer leaves."""
    import shutil

    from lerobot_conformal.recording import dataset_is_intact

    good = tmp_path / "good"
    small_dataset(good)
    assert dataset_is_intact(good, 2)
    assert not dataset_is_intact(good, 3)  # an episode state.json counts is missing
    cases = {
        "no footer": lambda root: _truncate(next((root / "data").rglob("*.parquet"))),
        "no episode metadata": lambda root: shutil.rmtree(root / "meta" / "episodes"),
        "no info": lambda root: (root / "meta" / "info.json").unlink(),
        "bad info": lambda root: (root / "meta" / "info.json").write_text("{"),
    }
    for name, breaks in cases.items():
        root = tmp_path / name.replace(" ", "_")
        shutil.copytree(good, root)
        breaks(root)
        assert not dataset_is_intact(root, 2), name
    # what a SIGKILL leaves: episodes saved, never finalized (writers open, footers unwritten)
    killed = small_dataset(tmp_path / "killed", finalize=False)
    assert not dataset_is_intact(tmp_path / "killed", 2)
    killed.finalize()
    assert dataset_is_intact(tmp_path / "killed", 2)


def _truncate(path):
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def test_the_journal_round_trips_frames_and_summaries_atomically(tmp_path):
    from lerobot_conformal.recording import EpisodeJournal

    journal = EpisodeJournal(tmp_path / "journal")
    frames = [{"action": np.arange(3, dtype=np.float32), "task": "x"}]
    journal.write(4, frames, {"episode": 4})
    journal.write(1, frames, {"episode": 1})
    (tmp_path / "journal" / "episode_000007.tmp").write_bytes(b"half")  # a write that was killed
    assert journal.indices() == [1, 4]
    assert journal.summary(4) == {"episode": 4}
    np.testing.assert_array_equal(journal.read(1)[0]["action"], frames[0]["action"])
