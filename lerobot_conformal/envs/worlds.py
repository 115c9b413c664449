"""The worlds our tools run in, behind one small interface.

A `World` makes its gymnasium env (state only or with camera images), its scripted expert,
resets episodes reproducibly, and names the LeRobotDataset features of its observations;
each world is a subclass (ReachWorld, PickWorld), made by get_world(name). Observation
helpers take (env, obs).

- "conformal_reach": our MuJoCo task (reach.py), 10 Hz, 4-D action;
- "panda_pick": lerobot's gym_hil PandaPickCube (Franka Panda, MuJoCo), 10 Hz, 4-D action
  (gym_hil's end-effector wrapper: xyz steps and a gripper command), reset delay 0, and the
  global np.random seeded per episode because gym_hil draws the cube position from it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np

from lerobot_conformal.envs import REACH_GYM_ID  # importing the package registers the gym id
from lerobot_conformal.envs.experts import PICK_STRATEGIES, REACH_STRATEGIES, PickExpert, ReachExpert

WORLD_NAMES = ("conformal_reach", "panda_pick")


@dataclass
class World:
    """What every world shares; ReachWorld and PickWorld add what differs (get_world makes them)."""

    name: str
    task: str  # the dataset's task string
    fps: int
    max_steps: int
    strategies: tuple[str, ...]
    state_dim: int
    env_state_dim: int
    action_dim: int
    robot_type: str
    image_keys: tuple[str, ...]  # camera names when images are on
    action_low: np.ndarray
    action_high: np.ndarray
    position_scale: float  # metres per unit of the xyz action dims (for drawing the tube)
    motion_dims: tuple[int, ...]  # action dims that command motion (DART noise goes there, not on a gripper)

    expert_class: ClassVar[Callable[..., Any]]

    def effector_position(self, state: np.ndarray) -> np.ndarray:
        """The end effector's xyz from observation.state."""
        raise NotImplementedError

    def scene(self, env_state: np.ndarray) -> dict[str, np.ndarray]:
        """Named scene objects from observation.environment_state (for rerun)."""
        raise NotImplementedError

    def make_env(self, images: bool = False) -> gym.Env:
        raise NotImplementedError

    def make_expert(self, strategy: str | None = None, **params):
        strategy = strategy or self.strategies[0]
        if strategy not in self.strategies:
            raise ValueError(
                f"unknown {self.name} strategy {strategy!r}; valid strategies: {list(self.strategies)}"
            )
        return self.expert_class(strategy=strategy, **params)

    def reset(self, env: gym.Env, seed: int, layout_offset: tuple[float, float] = (0.0, 0.0)):
        """Reset for one episode, reproducibly from `seed`."""
        raise NotImplementedError

    def expert_observation(self, env: gym.Env, obs: dict[str, Any]) -> dict[str, np.ndarray]:
        """What the scripted expert reads: the state observation (with privileged simulator
        state where a world's image observation lacks it)."""
        return obs

    def state_observation(self, env: gym.Env, obs: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
        """(observation.state, observation.environment_state) as float32 arrays."""
        full = self.expert_observation(env, obs)
        return np.asarray(full["agent_pos"], dtype=np.float32), np.asarray(
            full["environment_state"], dtype=np.float32
        )

    def images(self, obs: dict[str, Any]) -> dict[str, np.ndarray]:
        pixels = obs.get("pixels")
        if pixels is None:
            return {}
        return {key: np.asarray(value) for key, value in pixels.items()}

    @staticmethod
    def success(info: dict[str, Any]) -> bool:
        return bool(info.get("is_success", info.get("succeed", False)))

    def dataset_features(
        self, images: bool, image_shape: tuple[int, int, int] | None = None
    ) -> dict[str, dict]:
        """LeRobotDataset features of this world's frames (lerobot's names and dtypes)."""
        features = {
            "observation.state": {"dtype": "float32", "shape": (self.state_dim,), "names": None},
            "observation.environment_state": {
                "dtype": "float32",
                "shape": (self.env_state_dim,),
                "names": None,
            },
            "action": {"dtype": "float32", "shape": (self.action_dim,), "names": None},
        }
        if images:
            for key in self.image_keys:
                features[f"observation.images.{key}"] = {
                    "dtype": "video",
                    "shape": image_shape or (96, 96, 3),
                    "names": ["height", "width", "channels"],
                }
        return features


@dataclass
class ReachWorld(World):
    """conformal_reach: the effector's pose first in the state; goal and pillar in the env
    state; layout shifts through reset options."""

    expert_class: ClassVar[Callable[..., Any]] = ReachExpert

    def effector_position(self, state: np.ndarray) -> np.ndarray:
        return np.asarray(state[:3], dtype=np.float64)

    def scene(self, env_state: np.ndarray) -> dict[str, np.ndarray]:
        return {"goal": env_state[:3], "pillar": env_state[4:8]}

    def make_env(self, images: bool = False) -> gym.Env:
        return gym.make(REACH_GYM_ID, obs_type="pixels_agent_pos" if images else "state")

    def reset(self, env: gym.Env, seed: int, layout_offset: tuple[float, float] = (0.0, 0.0)):
        return env.reset(seed=seed, options={"layout_offset": layout_offset})


@dataclass
class PickWorld(World):
    """panda_pick: the effector's xyz last in gym_hil's state, the cube in the env state
    (read from the simulator when the image observation drops it); no layout shifts."""

    expert_class: ClassVar[Callable[..., Any]] = PickExpert

    def effector_position(self, state: np.ndarray) -> np.ndarray:
        return np.asarray(state[-3:], dtype=np.float64)

    def scene(self, env_state: np.ndarray) -> dict[str, np.ndarray]:
        return {"cube": env_state[:3]}

    def make_env(self, images: bool = False) -> gym.Env:
        return _make_pick(images)

    def reset(self, env: gym.Env, seed: int, layout_offset: tuple[float, float] = (0.0, 0.0)):
        if layout_offset != (0.0, 0.0):
            raise ValueError("environment shifts (layout_offset) are only available in conformal_reach")
        return env.reset(seed=seed)  # seeded through SeedGlobalRandom

    def expert_observation(self, env: gym.Env, obs: dict[str, Any]) -> dict[str, np.ndarray]:
        if "environment_state" in obs:
            return obs
        inner = env.unwrapped  # gym_hil's image observation has no cube position
        return {
            **obs,
            "environment_state": np.asarray(inner._data.sensor("block_pos").data, dtype=np.float32),
        }


class SeedGlobalRandom(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """gym_hil draws the cube position from the global np.random, so reset(seed=...) alone
    is not reproducible; this wrapper seeds np.random from the reset seed first."""

    def __init__(self, env: gym.Env) -> None:
        gym.utils.RecordConstructorArgs.__init__(self)
        gym.Wrapper.__init__(self, env)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        if seed is not None:
            np.random.seed(seed)
        return self.env.reset(seed=seed, options=options)


def _fast_offscreen_rendering(env: gym.Env) -> gym.Env:
    """Shadows off and no multisampling for gym_hil's offscreen cameras: with software GL
    (EGL on llvmpipe, as on these machines) its default settings render at ~1 step/s."""
    import mujoco

    inner = env.unwrapped
    model = inner._model
    model.light_castshadow[:] = 0
    model.vis.quality.offsamples = 0
    if getattr(inner, "_viewer", None) is not None:  # the renderer keeps its framebuffer: rebuild it
        size = (inner._viewer.height, inner._viewer.width)
        inner._viewer.close()
        inner._viewer = mujoco.Renderer(model, height=size[0], width=size[1])
    return env


def _make_pick(images: bool) -> gym.Env:
    import gym_hil  # noqa: F401  (registers gym_hil/*)

    return SeedGlobalRandom(
        _fast_offscreen_rendering(
            gym.make(
                "gym_hil/PandaPickCube-v0",
                reset_delay_seconds=0.0,
                random_block_position=True,
                image_obs=images,
                render_mode="rgb_array",
            )
        )
    )


_WORLDS: dict[str, tuple[type[World], dict[str, Any]]] = {
    "conformal_reach": (ReachWorld, dict(
        task="Reach the green pose without touching the red pillar.",
        fps=10, max_steps=100, strategies=REACH_STRATEGIES, state_dim=4, env_state_dim=8, action_dim=4,
        robot_type="conformal_reach_effector", image_keys=("overview",),
        action_low=np.full(4, -1.0), action_high=np.full(4, 1.0), position_scale=0.03, motion_dims=(0, 1, 2, 3),
    )),
    "panda_pick": (PickWorld, dict(
        task="Pick up the cube.",
        fps=10, max_steps=100, strategies=PICK_STRATEGIES, state_dim=18, env_state_dim=3, action_dim=4,
        robot_type="panda", image_keys=("front", "wrist"),
        action_low=np.array([-1.0, -1.0, -1.0, 0.0]), action_high=np.array([1.0, 1.0, 1.0, 2.0]), position_scale=0.025,
        motion_dims=(0, 1, 2),
    )),
}  # fmt: skip


def get_world(name: str) -> World:
    if name not in _WORLDS:
        raise ValueError(f"unknown world {name!r}; valid worlds: {list(WORLD_NAMES)}")
    cls, settings = _WORLDS[name]
    return cls(name=name, **settings)
