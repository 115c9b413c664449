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

from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

VIZ_MODES = ("save", "spawn", "connect")


class TubeLogger:
    def __init__(
        self,
        world,
        group_kinds: dict[str, tuple[list[int], str]],
        tau: float,
        mode: str = "save",
        path: str | Path | None = None,
        display_ip: str | None = None,
        display_port: int = 9876,
        app_id: str = "lerobot_conformal",
    ) -> None:
        if mode not in VIZ_MODES:
            raise ValueError(f"viz mode must be one of {VIZ_MODES}, got {mode!r}")
        self.world = world
        self.tau = float(tau)
        position = group_kinds.get("position")
        self.position = position if position is not None and len(position[0]) == 3 else None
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
        self.recording.log("plots/uncertainty/tau", rr.SeriesLines(colors=[0, 0, 0], names="tau"), static=True)
        self.recording.log("plots/uncertainty/u", rr.SeriesLines(colors=[128, 0, 160], names="u_t"), static=True)
        self.recording.log("plots/queries/robot", rr.SeriesPoints(colors=[220, 40, 40], names="robot asked"), static=True)
        self.recording.log("plots/queries/human", rr.SeriesPoints(colors=[40, 90, 220], names="human stepped in"), static=True)

    @classmethod
    def from_config(cls, cfg, policy, out: Path) -> TubeLogger:
        from lerobot_conformal.envs.worlds import get_world

        kinds = {g.name: (list(g.dims), g.kind) for g in policy.intervals.groups}
        return cls(
            get_world(cfg.world), kinds, policy.config.conformal.ask.tau, mode=cfg.viz,
            path=out / "run.rrd", display_ip=cfg.display_ip, display_port=cfg.display_port,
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
        return rrb.Blueprint(rrb.Horizontal(rrb.Vertical(*left), plots, column_shares=[2, 3]), collapse_panels=True)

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
        source: int,
        covered: bool,
        images: dict[str, np.ndarray] | None = None,
    ) -> None:
        rec = self.recording
        rec.set_time("step", sequence=self.global_step)
        rec.set_time("episode", sequence=episode)
        rec.set_time("round", sequence=round_index)
        self.global_step += 1
        self._steps += 1
        self._covered += bool(covered)
        rec.log("plots/uncertainty/u", rr.Scalars(float(uncertainty)))
        rec.log("plots/uncertainty/tau", rr.Scalars(self.tau))
        rec.log("plots/coverage/running", rr.Scalars(self._covered / self._steps))
        if source == 1:
            rec.log("plots/queries/robot", rr.Scalars(1.0))
        elif source == 2:
            rec.log("plots/queries/human", rr.Scalars(1.0))
        for d in range(interval.prediction.shape[1]):
            rec.log(f"plots/action/dim{d}/prediction", rr.Scalars(float(interval.prediction[0, d])))
            rec.log(f"plots/action/dim{d}/lo", rr.Scalars(float(interval.lo[0, d])))
            rec.log(f"plots/action/dim{d}/hi", rr.Scalars(float(interval.hi[0, d])))
        if images:
            for name, image in images.items():
                rec.log(f"camera/{name}", rr.Image(image))
        if self.position is None or effector is None:
            return
        for name, value in scene.items():
            rec.log(f"world/{name}", _scene_archetype(name, value))
        rec.log("world/effector", rr.Points3D([effector], radii=0.008, colors=[40, 90, 220]))
        centers, half_sizes = self.tube(effector, interval)
        rec.log("world/prediction", rr.LineStrips3D([np.vstack([effector, centers])], colors=[250, 170, 20], radii=0.002))
        dims, kind = self.position
        if kind == "norm":
            rec.log("world/tube", rr.Ellipsoids3D(centers=centers, half_sizes=half_sizes, colors=[220, 40, 40, 60], fill_mode="solid"))
        else:
            rec.log("world/tube", rr.Boxes3D(centers=centers, half_sizes=half_sizes, colors=[220, 40, 40, 60], fill_mode="solid"))
        if label is not None:
            target = effector + np.asarray(label)[dims] * self.world.position_scale
            rec.log("world/label", rr.Points3D([target], radii=0.01, colors=[40, 200, 80]))
        else:
            rec.log("world/label", rr.Clear(recursive=False))

    def tube(self, effector: np.ndarray, interval) -> tuple[np.ndarray, np.ndarray]:
        """Centres (the integrated predicted path) and half-sizes (metres) of the tube."""
        dims, _ = self.position
        scale = self.world.position_scale
        steps = interval.prediction[:, dims] * scale
        centers = effector[None, :] + np.cumsum(steps, axis=0)
        half_sizes = (interval.hi[:, dims] - interval.lo[:, dims]) / 2 * scale
        return centers, half_sizes

    def close(self) -> None:
        self.recording.flush()
        self.recording.disconnect()


def _scene_archetype(name: str, value: np.ndarray):
    value = np.asarray(value, dtype=np.float64)
    if name == "pillar":  # x, y, radius, height
        x, y, radius, height = value
        return rr.Cylinders3D(lengths=[height], radii=[radius], centers=[[x, y, height / 2]], colors=[200, 50, 50, 120])
    if name == "cube":
        return rr.Boxes3D(centers=[value], half_sizes=[[0.02, 0.02, 0.02]], colors=[200, 50, 50])
    return rr.Points3D([value[:3]], radii=0.012, colors=[40, 200, 80])
