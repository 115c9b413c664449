"""conformal_reach: reach a goal pose past a pillar with a 4-DoF end effector, in MuJoCo.

The effector (x, y, z slides and a yaw hinge, position-servoed; assets/conformal_reach.xml)
starts on one side of a pillar and must reach a goal pose on the other side, to within
`success_tolerance` in position and `yaw_tolerance` in yaw, without touching the pillar.
Around it on the left, on the right, or over it: the task is multimodal on purpose, so an
expert can change its way of doing it (expert shift).

Action (4,) in [-1, 1]: a position/yaw increment of the servo targets, scaled by
`max_step` (m) and `max_yaw_step` (rad) per control step; values outside [-1, 1] are clipped
(the action space's bounds), NaN raises. Observation:
- agent_pos (4): effector x, y, z, yaw (no velocities: a cloned policy would copy its
  previous command from them);
- environment_state (8): goal x, y, z, yaw; pillar x, y, radius, height;
- pixels {"overview": (96, 96, 3) uint8} from the overview camera, when
  obs_type="pixels_agent_pos".

Start, goal and pillar are drawn per episode from ranges (`ReachLayout`), shifted by an
optional per-episode offset (environment shift, see shifts.py) passed as reset options.
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib.resources import files
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

OBS_TYPES = ("state", "pixels_agent_pos")


@dataclass(frozen=True)
class ReachLayout:
    """Per-episode sampling ranges (metres, radians)."""

    start_x: tuple[float, float] = (-0.27, -0.22)
    start_y: tuple[float, float] = (-0.04, 0.04)
    start_z: tuple[float, float] = (0.04, 0.07)
    goal_x: tuple[float, float] = (0.2, 0.26)
    goal_y: tuple[float, float] = (-0.05, 0.05)
    goal_z: tuple[float, float] = (0.04, 0.08)
    goal_yaw: tuple[float, float] = (-1.2, 1.2)
    pillar_x: tuple[float, float] = (-0.02, 0.02)
    pillar_y: tuple[float, float] = (-0.02, 0.02)
    pillar_radius: tuple[float, float] = (0.035, 0.05)
    pillar_height: tuple[float, float] = (0.09, 0.13)


class ConformalReachEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        obs_type: str = "state",
        render_mode: str | None = "rgb_array",
        image_size: int = 96,
        control_hz: int = 10,
        max_step: float = 0.03,
        max_yaw_step: float = 0.2,
        success_tolerance: float = 0.025,
        yaw_tolerance: float = 0.25,
        layout: ReachLayout | None = None,
    ) -> None:
        if obs_type not in OBS_TYPES:
            raise ValueError(f"obs_type must be one of {OBS_TYPES}, got {obs_type!r}")
        self.obs_type = obs_type
        self.render_mode = render_mode
        self.image_size = int(image_size)
        self.max_step = float(max_step)
        self.max_yaw_step = float(max_yaw_step)
        self.success_tolerance = float(success_tolerance)
        self.yaw_tolerance = float(yaw_tolerance)
        self.layout = layout or ReachLayout()
        xml = files("lerobot_conformal.envs").joinpath("assets/conformal_reach.xml").read_text()
        self.model = mujoco.MjModel.from_xml_string(xml)
        self.model.vis.global_.offwidth = max(self.image_size, 96)
        self.model.vis.global_.offheight = max(self.image_size, 96)
        self.data = mujoco.MjData(self.model)
        self.n_substeps = max(1, int(round(1.0 / (control_hz * self.model.opt.timestep))))
        self.metadata = {**self.metadata, "render_fps": control_hz}
        self._effector_geoms = {self.model.geom("effector").id, self.model.geom("effector_tip").id}
        self._obstacle_geom = self.model.geom("obstacle").id
        self._obstacle_mocap = self.model.body("obstacle").mocapid[0]
        self._goal_mocap = self.model.body("goal").mocapid[0]
        self._ctrl_low = self.model.actuator_ctrlrange[:, 0].copy()
        self._ctrl_high = self.model.actuator_ctrlrange[:, 1].copy()
        self.action_space = spaces.Box(-1.0, 1.0, (4,), dtype=np.float32)
        state = {
            "agent_pos": spaces.Box(-np.inf, np.inf, (4,), dtype=np.float32),
            "environment_state": spaces.Box(-np.inf, np.inf, (8,), dtype=np.float32),
        }
        if obs_type == "pixels_agent_pos":
            # A dict of cameras, as gym_hil and aloha have: lerobot maps pixels/<name> to
            # observation.images.<name>.
            image = spaces.Box(0, 255, (self.image_size, self.image_size, 3), dtype=np.uint8)
            state["pixels"] = spaces.Dict({"overview": image})
        self.observation_space = spaces.Dict(state)
        self._renderer: mujoco.Renderer | None = None
        self.goal = np.zeros(4)
        self.pillar = np.zeros(4)  # x, y, radius, height
        self.collided = False

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = options or {}
        offset = np.asarray(
            options.get("layout_offset", (0.0, 0.0)), dtype=np.float64
        )  # (dx goal, dy goal/pillar)
        if offset.shape != (2,) or not np.isfinite(offset).all():
            raise ValueError(
                f"layout_offset must be two finite numbers (dx, dy), got {options.get('layout_offset')}"
            )
        rng = self.np_random
        L = self.layout
        u = lambda r: float(rng.uniform(*r))  # noqa: E731
        start = np.array([u(L.start_x), u(L.start_y), u(L.start_z), u((-0.3, 0.3))])
        self.goal = np.array([u(L.goal_x) + offset[0], u(L.goal_y) + offset[1], u(L.goal_z), u(L.goal_yaw)])
        self.pillar = np.array(
            [u(L.pillar_x), u(L.pillar_y) + offset[1] / 2, u(L.pillar_radius), u(L.pillar_height)]
        )
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[:4] = start
        self.data.ctrl[:4] = start
        size = self.model.geom_size[self._obstacle_geom]
        size[0], size[1] = self.pillar[2], self.pillar[3] / 2
        self.model.geom_pos[self._obstacle_geom][2] = self.pillar[3] / 2
        self.model.geom_rbound[self._obstacle_geom] = float(np.hypot(size[0], size[1]))
        self.data.mocap_pos[self._obstacle_mocap] = (self.pillar[0], self.pillar[1], 0.0)
        self.data.mocap_pos[self._goal_mocap] = self.goal[:3]
        self.data.mocap_quat[self._goal_mocap] = (
            np.cos(self.goal[3] / 2),
            0.0,
            0.0,
            np.sin(self.goal[3] / 2),
        )
        mujoco.mj_forward(self.model, self.data)
        self.collided = False
        return self._observation(), self._info()

    def step(self, action):
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (4,):
            raise ValueError(f"action has shape {action.shape}, expected (4,)")
        if not np.isfinite(action).all():
            raise ValueError(f"action has non-finite entries: {action}")
        action = np.clip(action, -1.0, 1.0)
        scale = np.array([self.max_step, self.max_step, self.max_step, self.max_yaw_step])
        target = np.clip(self.data.qpos[:4] + action * scale, self._ctrl_low, self._ctrl_high)
        self.data.ctrl[:4] = target
        for _ in range(self.n_substeps):
            mujoco.mj_step(self.model, self.data)
            self.collided = self.collided or self._touching_pillar()
        info = self._info()
        success = bool(info["is_success"])
        reward = 1.0 if success else -float(info["distance"])
        terminated = success or self.collided
        return self._observation(), reward, terminated, False, info

    def render(self) -> np.ndarray:
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, self.image_size, self.image_size)
        self._renderer.update_scene(self.data, camera="overview")
        return self._renderer.render()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # --------------------------------------------------------------- internals
    @property
    def effector_pose(self) -> np.ndarray:
        return self.data.qpos[:4].copy()

    def _touching_pillar(self) -> bool:
        for i in range(self.data.ncon):
            contact = self.data.contact[i]
            pair = {contact.geom1, contact.geom2}
            if self._obstacle_geom in pair and pair & self._effector_geoms:
                return True
        return False

    def _yaw_error(self) -> float:
        return float((self.goal[3] - self.data.qpos[3] + np.pi) % (2 * np.pi) - np.pi)

    def _info(self) -> dict[str, Any]:
        distance = float(np.linalg.norm(self.data.qpos[:3] - self.goal[:3]))
        yaw_error = abs(self._yaw_error())
        success = distance < self.success_tolerance and yaw_error < self.yaw_tolerance and not self.collided
        return {
            "is_success": success,
            "collision": self.collided,
            "distance": distance,
            "yaw_error": yaw_error,
        }

    def _observation(self) -> dict[str, np.ndarray]:
        obs = {
            # The pose only: velocities mostly echo the last command, which invites a cloned
            # policy to copy its previous action (causal confusion) instead of the task.
            "agent_pos": self.data.qpos[:4].astype(np.float32),
            "environment_state": np.concatenate([self.goal, self.pillar]).astype(np.float32),
        }
        if self.obs_type == "pixels_agent_pos":
            obs["pixels"] = {"overview": self.render()}
        return obs
