"""rerun: write an .rrd and read it back with rerun's own reader."""

from __future__ import annotations

import numpy as np

from lerobot_conformal.envs.worlds import get_world
from lerobot_conformal.intervals import ChunkIntervals, ScoreGroup
from lerobot_conformal.viz import TubeLogger


def logged(groups, path, steps=6, horizon=4):
    world = get_world("conformal_reach")
    intervals = ChunkIntervals(4, horizon, groups)
    rng = np.random.default_rng(0)
    intervals.set_q0(
        signed=rng.uniform(0.05, 0.3, intervals.signed.shape),
        norm=rng.uniform(0.05, 0.3, intervals.norm.shape),
    )
    logger = TubeLogger(world, groups, tau=0.2, mode="save", path=path)
    sent = []
    for t in range(steps):
        chunk = rng.uniform(-1, 1, (horizon, 4))
        interval = intervals.interval(chunk)
        effector = rng.uniform(-0.2, 0.2, 3)
        logger.log_step(episode=0, round_index=0, step=t, effector=effector, scene={"goal": np.zeros(3), "pillar": np.array([0, 0, 0.05, 0.1])},
                        interval=interval, uncertainty=0.1 * t, label=chunk[0] if t % 2 else None, source=t % 3, covered=True)  # fmt: skip
        sent.append(logger.tube(effector, interval) if logger.position is not None else None)
    logger.close()
    return sent


def test_tube_boxes_equal_the_logged_intervals(tmp_path, read_rrd):
    groups = [ScoreGroup("position", [0, 1, 2], "signed"), ScoreGroup("yaw", [3], "signed")]
    sent = logged(groups, tmp_path / "boxes.rrd")
    entries = read_rrd(tmp_path / "boxes.rrd")
    for entity in (
        "/world/tube",
        "/world/prediction",
        "/world/effector",
        "/world/pillar",
        "/plots/uncertainty/u",
        "/plots/action/dim3/hi",
    ):
        assert entity in entries, entity
    tube = sorted(
        (row for row in entries["/world/tube"] if row.get("step") is not None), key=lambda r: r["step"]
    )
    assert [row["step"] for row in tube] == list(range(6))  # one entry per loop step
    for row, (centers, half_sizes) in zip(tube, sent):
        assert len(row["Boxes3D:half_sizes"]) == 4  # a box per predicted step of the chunk
        np.testing.assert_allclose(np.array(row["Boxes3D:half_sizes"]), half_sizes, rtol=1e-6)
        np.testing.assert_allclose(np.array(row["Boxes3D:centers"]), centers, rtol=1e-6)
    steps = sorted(r["step"] for r in entries["/plots/uncertainty/u"] if r.get("step") is not None)
    assert steps == list(range(6))


def test_norm_position_group_is_drawn_as_balls(tmp_path, read_rrd):
    groups = [ScoreGroup("position", [0, 1, 2], "norm"), ScoreGroup("yaw", [3], "signed")]
    sent = logged(groups, tmp_path / "balls.rrd", steps=3)
    entries = read_rrd(tmp_path / "balls.rrd")
    tube = sorted(
        (row for row in entries["/world/tube"] if row.get("step") is not None), key=lambda r: r["step"]
    )
    assert "Ellipsoids3D:half_sizes" in tube[0]
    for row, (_, half_sizes) in zip(tube, sent):
        sizes = np.array(row["Ellipsoids3D:half_sizes"])
        np.testing.assert_allclose(sizes, half_sizes, rtol=1e-6)
        np.testing.assert_allclose(sizes[:, 0], sizes[:, 1], rtol=1e-6)  # a ball: equal axes


def test_no_position_group_gives_time_series_only(tmp_path, read_rrd):
    groups = [ScoreGroup(f"dim{d}", [d], "signed") for d in range(4)]
    logged(groups, tmp_path / "series.rrd", steps=2)
    entries = read_rrd(tmp_path / "series.rrd")
    assert "/world/tube" not in entries and "/plots/action/dim0/prediction" in entries
