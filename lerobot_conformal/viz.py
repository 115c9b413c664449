"""rerun views of a deployment: the interval "tube" around the predicted motion, live or saved.

On a `step` timeline (plus `episode` and `round`):
- world/effector, world/goal, world/pillar, world/cube: the scene (what the world has);
- world/prediction: the predicted chunk as a path (its position commands integrated from
  the effector's position, in metres via the world's action scale);
- world/tube: the interval at each predicted step of that path: boxes for signed position
  dims, balls (ellipsoids) for a norm position group, half-sizes = the interval's half
  widths in metres;
- world/label: the expert's action, when a label arrives, as the point it moves to;
- plots/uncertainty: u_t and tau; plots/action/<dim>/{prediction,lo,hi}: every action dim
  with its band; plots/coverage: running coverage; plots/queries/{robot,human}: events;
- camera/<name>: camera images when the run records them.
Action spaces with no 3-D position group get the time series only.

Modes: "save" (an .rrd file, viewer not needed), "spawn" (a local viewer), "connect" (a
remote viewer at display_ip:display_port, lerobot's convention).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from lerobot_conformal.envs.worlds import World
from lerobot_conformal.intervals import ScoreGroup
from lerobot_conformal.recording import QuerySource

VIZ_MODES = ("save", "spawn", "connect")


class TubeLogger:
    """Logs a deployment's steps to rerun. `groups` are the policy's score groups
    (`policy.intervals.groups`): a 3-D group named "position" is drawn as the tube."""

    def __init__(
        self,
        world: World,
        groups: Sequence[ScoreGroup],
        tau: float | None,
        mode: str = "save",
        path: str | Path | None = None,
        display_ip: str | None = None,
        display_port: int = 9876,
        app_id: str = "lerobot_conformal",
    ) -> None:
        if mode not in VIZ_MODES:
            raise ValueError(f"viz mode must be one of {VIZ_MODES}, got {mode!r}")
        self.world = world
        self.tau = None if tau is None else float(tau)
        position = next((g for g in groups if g.name == "position"), None)
        self.position = position if position is not None and len(position.dims) == 3 else None
        self.recording = rr.RecordingStream(app_id)
        if mode == "save":
            if path is None:
                raise ValueError("viz mode 'save' needs a path for the .rrd file")
            self.recording.save(str(path))
        elif mode == "spawn":
            self.recording.spawn()
        else:
            if not display_ip:
                raise ValueError("viz mode 'connect' needs display_ip")
            self.recording.connect_grpc(f"rerun+http://{display_ip}:{display_port}/proxy")
        self.recording.send_blueprint(self._blueprint())
        self.global_step = 0
        self._covered = 0
        self._steps = 0
        self._times: list[tuple[int, int, int]] = []
        self._series: dict[str, list[float]] = {}
        self._scene_episode: int | None = None
        self._spatial: list = []
        self.recording.log(
            "plots/uncertainty/tau", rr.SeriesLines(colors=[0, 0, 0], names="tau"), static=True
        )
        self.recording.log(
            "plots/uncertainty/u", rr.SeriesLines(colors=[128, 0, 160], names="u_t"), static=True
        )
        self.recording.log(
            "plots/queries/robot", rr.SeriesPoints(colors=[220, 40, 40], names="robot asked"), static=True
        )
        self.recording.log(
            "plots/queries/human",
            rr.SeriesPoints(colors=[40, 90, 220], names="human stepped in"),
            static=True,
        )
        if self.position is not None:
            self._log_spatial_styles()

    def _log_spatial_styles(self) -> None:
        """Styles once, as static components; the per-step geometry comes in flush()."""
        self.recording.log(
            "world/effector", rr.Points3D.from_fields(radii=0.008, colors=[40, 90, 220]), static=True
        )
        self.recording.log(
            "world/prediction", rr.LineStrips3D.from_fields(radii=0.002, colors=[250, 170, 20]), static=True
        )
        self.recording.log(
            "world/label", rr.Points3D.from_fields(radii=0.01, colors=[40, 200, 80]), static=True
        )
        tube = rr.Ellipsoids3D if self.position.kind == "norm" else rr.Boxes3D
        self.recording.log(
            "world/tube", tube.from_fields(colors=[220, 40, 40, 60], fill_mode="solid"), static=True
        )

    @classmethod
    def from_config(cls, cfg, policy, out: Path, world: World, tau: float | None) -> TubeLogger:
        """The logger of a deployment run (a DaggerConfig): its viz settings, the policy's score
        groups, the run's world and the conformal gate's tau (None: no tau line)."""
        return cls(
            world, policy.intervals.groups, tau, mode=cfg.viz, path=out / "run.rrd", display_ip=cfg.display_ip,
            display_port=cfg.display_port,
        )  # fmt: skip

    def _blueprint(self) -> rrb.Blueprint:
        plots = rrb.Vertical(
            rrb.TimeSeriesView(origin="plots/uncertainty", name="u_t and tau"),
            rrb.TimeSeriesView(origin="plots/action", name="actions and intervals"),
            rrb.Horizontal(
                rrb.TimeSeriesView(origin="plots/coverage", name="running coverage"),
                rrb.TimeSeriesView(origin="plots/queries", name="queries"),
            ),
        )
        left = [rrb.Spatial3DView(origin="world", name="tube")] if self.position is not None else []
        left.append(rrb.Spatial2DView(origin="camera", name="camera"))
        return rrb.Blueprint(
            rrb.Horizontal(rrb.Vertical(*left), plots, column_shares=[2, 3]), collapse_panels=True
        )

    # ------------------------------------------------------------------ logging
    def log_step(
        self,
        *,
        episode: int,
        round_index: int,
        step: int,
        effector: np.ndarray | None,
        scene: dict[str, np.ndarray],
        interval,
        uncertainty: float,
        label: np.ndarray | None,
        source: QuerySource | int,
        covered: bool,
        images: dict[str, np.ndarray] | None = None,
    ) -> None:
        rec = self.recording
        rec.set_time("step", sequence=self.global_step)
        rec.set_time("episode", sequence=episode)
        rec.set_time("round", sequence=round_index)
        self._times.append((self.global_step, episode, round_index))
        self.global_step += 1
        self._steps += 1
        self._covered += bool(covered)
        # Time series are buffered and sent as columns once per episode (flush()): one
        # rr.log per scalar per step cost ~0.1 ms each, most of the logging time.
        series = self._series
        series.setdefault("plots/uncertainty/u", []).append(float(uncertainty))
        if self.tau is not None:
            series.setdefault("plots/uncertainty/tau", []).append(self.tau)
        series.setdefault("plots/coverage/running", []).append(self._covered / self._steps)
        for name, flag in (
            ("plots/queries/robot", source == QuerySource.ROBOT),
            ("plots/queries/human", source == QuerySource.HUMAN),
        ):
            series.setdefault(name, []).append(1.0 if flag else float("nan"))
        for d in range(interval.prediction.shape[1]):
            series.setdefault(f"plots/action/dim{d}/prediction", []).append(float(interval.prediction[0, d]))
            series.setdefault(f"plots/action/dim{d}/lo", []).append(float(interval.lo[0, d]))
            series.setdefault(f"plots/action/dim{d}/hi", []).append(float(interval.hi[0, d]))
        if images:
            for name, image in images.items():
                rec.log(f"camera/{name}", rr.Image(image))
        if self.position is None or effector is None:
            return
        if episode != self._scene_episode:  # the scene is fixed within an episode
            for name, value in scene.items():
                rec.log(f"world/{name}", _scene_archetype(name, value))
            self._scene_episode = episode
        # Buffered like the time series, sent as columns in flush().
        centers, half_sizes = self.tube(effector, interval)
        dims = self.position.dims
        label_point = (
            effector + np.asarray(label)[dims] * self.world.position_scale if label is not None else None
        )
        self._spatial.append((np.asarray(effector, dtype=np.float64), centers, half_sizes, label_point))

    def tube(self, effector: np.ndarray, interval) -> tuple[np.ndarray, np.ndarray]:
        """Centres (the integrated predicted path) and half-sizes (metres) of the tube."""
        dims = self.position.dims
        scale = self.world.position_scale
        steps = interval.prediction[:, dims] * scale
        centers = effector[None, :] + np.cumsum(steps, axis=0)
        half_sizes = (interval.hi[:, dims] - interval.lo[:, dims]) / 2 * scale
        return centers, half_sizes

    def flush(self) -> None:
        """Send the buffered time series (called at the end of every episode and on close)."""
        if not self._times:
            return
        steps, episodes, rounds = (np.array(column) for column in zip(*self._times))
        indexes = [
            rr.TimeColumn("step", sequence=steps),
            rr.TimeColumn("episode", sequence=episodes),
            rr.TimeColumn("round", sequence=rounds),
        ]
        for entity, values in self._series.items():
            self.recording.send_columns(
                entity, indexes=indexes, columns=rr.Scalars.columns(scalars=np.array(values))
            )
        if self._spatial:
            self._send_spatial(indexes)
        self._times, self._series, self._spatial = [], {}, []

    def _send_spatial(self, indexes) -> None:
        effectors = np.stack([e for e, _, _, _ in self._spatial])
        centers = [c for _, c, _, _ in self._spatial]
        half_sizes = [h for _, _, h, _ in self._spatial]
        lengths = [len(c) for c in centers]
        rec = self.recording
        rec.send_columns(
            "world/effector",
            indexes=indexes,
            columns=rr.Points3D.columns(positions=effectors).partition([1] * len(effectors)),
        )
        paths = [np.vstack([e, c]) for e, c in zip(effectors, centers)]
        rec.send_columns(
            "world/prediction",
            indexes=indexes,
            columns=rr.LineStrips3D.columns(strips=paths).partition([1] * len(paths)),
        )
        tube = rr.Ellipsoids3D if self.position.kind == "norm" else rr.Boxes3D
        rec.send_columns(
            "world/tube", indexes=indexes,
            columns=tube.columns(centers=np.concatenate(centers), half_sizes=np.concatenate(half_sizes)).partition(lengths),
        )  # fmt: skip
        labels = [label for _, _, _, label in self._spatial]
        points = np.array([label for label in labels if label is not None]).reshape(-1, 3)
        rec.send_columns(
            "world/label", indexes=indexes,
            columns=rr.Points3D.columns(positions=points).partition([0 if label is None else 1 for label in labels]),
        )  # fmt: skip

    def close(self) -> None:
        self.flush()
        self.recording.flush()
        self.recording.disconnect()


def _scene_archetype(name: str, value: np.ndarray):
    value = np.asarray(value, dtype=np.float64)
    if name == "pillar":  # x, y, radius, height
        x, y, radius, height = value
        return rr.Cylinders3D(
            lengths=[height], radii=[radius], centers=[[x, y, height / 2]], colors=[200, 50, 50, 120]
        )
    if name == "cube":
        return rr.Boxes3D(centers=[value], half_sizes=[[0.02, 0.02, 0.02]], colors=[200, 50, 50])
    return rr.Points3D([value[:3]], radii=0.012, colors=[40, 200, 80])
