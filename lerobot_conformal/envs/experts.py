"""Scripted experts whose way of doing the task can change (expert shift).

An expert is an object with `act(obs) -> action` and a settable `strategy`. It is a pure
function of the observation (no hidden phase), so it gives the action it would take in any
state: for labels wherever the robot asks, and for measuring alignment at every step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

REACH_STRATEGIES = ("left", "right", "over")
PICK_STRATEGIES = ("top", "side", "high")


def _check_strategy(strategy: str, valid: tuple[str, ...], world: str) -> str:
    if strategy not in valid:
        raise ValueError(f"unknown {world} strategy {strategy!r}; valid strategies: {list(valid)}")
    return strategy


@dataclass
class ReachExpert:
    """conformal_reach: around the pillar on the left, on the right, or over it.

    speed in (0, 1] scales every command; approach_offset (m) is the clearance kept from the
    pillar. Before passing the pillar the expert heads for a via point beside it (left or
    right of the pillar-to-goal direction) or above it (after rising clear of its top);
    once past it heads for the goal pose.
    """

    strategy: str = "left"
    speed: float = 1.0
    approach_offset: float = 0.045
    max_step: float = 0.03  # the env's action scale, m per step
    max_yaw_step: float = 0.2

    def __post_init__(self) -> None:
        _check_strategy(self.strategy, REACH_STRATEGIES, "reach")
        if not 0 < self.speed <= 1:
            raise ValueError(f"speed must be in (0, 1], got {self.speed}")
        if self.approach_offset <= 0:
            raise ValueError(f"approach_offset must be > 0, got {self.approach_offset}")

    def __setattr__(self, name, value):
        if name == "strategy":
            _check_strategy(value, REACH_STRATEGIES, "reach")
        super().__setattr__(name, value)

    def waypoint(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """Where the expert heads now (x, y, z)."""
        p = np.asarray(obs["agent_pos"][:3], dtype=np.float64)
        env = np.asarray(obs["environment_state"], dtype=np.float64)
        goal, pillar_xy, radius, height = env[:3], env[4:6], env[6], env[7]
        axis = goal[:2] - pillar_xy
        axis /= max(np.linalg.norm(axis), 1e-9)
        left = np.array([-axis[1], axis[0]])
        clearance = radius + self.approach_offset + 0.025  # + the effector's half-length
        along = float(np.dot(p[:2] - pillar_xy, axis))
        if along > clearance * 0.5:  # past the pillar
            return goal
        if self.strategy in ("left", "right"):
            side = 1.0 if self.strategy == "left" else -1.0
            lateral = float(np.dot(p[:2] - pillar_xy, left)) * side
            if along < -0.5 * clearance and lateral < 0.9 * clearance:
                # still behind the pillar and not yet out to the side: step out sideways first
                via_xy = pillar_xy + side * left * clearance * 1.1 - axis * clearance
            else:
                via_xy = pillar_xy + side * left * clearance * 1.1 + axis * clearance * 0.6
            return np.array([via_xy[0], via_xy[1], goal[2]])
        # over: rise clear of the top first, then cross above it
        top = height + self.approach_offset + 0.01
        horizontal = float(np.linalg.norm(p[:2] - pillar_xy))
        if p[2] < top - 0.005:
            if horizontal > clearance + 0.02:
                # far enough: approach while rising, stopping short of the pillar's rim
                toward = pillar_xy + (p[:2] - pillar_xy) / max(horizontal, 1e-9) * (clearance + 0.01)
                return np.array([toward[0], toward[1], top + 0.01])
            return np.array([p[0], p[1], top + 0.01])
        beyond = pillar_xy + axis * clearance
        return np.array([beyond[0], beyond[1], top + 0.01])

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        p = np.asarray(obs["agent_pos"][:4], dtype=np.float64)
        goal_yaw = float(obs["environment_state"][3])
        delta = self.waypoint(obs) - p[:3]
        move = delta / self.max_step
        norm = np.linalg.norm(move)
        if norm > 1.0:  # keep the direction, saturate the speed
            move /= norm
        yaw_error = (goal_yaw - p[3] + np.pi) % (2 * np.pi) - np.pi
        turn = np.clip(yaw_error / self.max_yaw_step, -1.0, 1.0)
        return (np.append(move, turn) * self.speed).astype(np.float32)


@dataclass
class PickExpert:
    """gym_hil PandaPickCube: above the cube, down, close, lift (four phases read off the
    state), with three ways of doing it:

    - "top": align above the cube, descend vertically;
    - "side": descend along a slanted path, coming in from the +y side of the cube;
    - "high": like top, but hover 10 cm higher before descending and lift faster.

    Actions are gym_hil's EEActionWrapper ones: xyz in [-1, 1] (x ee_step_size) and a
    gripper command in [0, 2] (1 keeps, 2 closes, 0 opens).
    """

    strategy: str = "top"
    step_size: float = 0.025  # gym_hil's DEFAULT_EE_STEP_SIZE per axis

    def __post_init__(self) -> None:
        _check_strategy(self.strategy, PICK_STRATEGIES, "pick")

    def __setattr__(self, name, value):
        if name == "strategy":
            _check_strategy(value, PICK_STRATEGIES, "pick")
        super().__setattr__(name, value)

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        agent = np.asarray(obs["agent_pos"], dtype=np.float64)
        tcp, gripper = agent[-3:], agent[-4] / 255.0  # gripper ctrl, 0 open .. 255 closed
        cube = np.asarray(obs["environment_state"], dtype=np.float64)
        hover = 0.1 if self.strategy != "high" else 0.2
        grasp_z = cube[2] + 0.005
        xy_error = cube[:2] - tcp[:2]
        gripper_command = 1.0
        if gripper > 0.5 and np.linalg.norm(cube - tcp) < 0.03:  # holding: lift
            target = np.array([tcp[0], tcp[1], cube[2] + 0.25])
            gripper_command = 2.0
        elif np.linalg.norm(xy_error) < 0.008 and tcp[2] < grasp_z + 0.012:  # at the cube: close
            target = tcp
            gripper_command = 2.0
        elif self.strategy == "side":
            # a slanted approach from the +y side, the gap closed 4 cm above the cube so the
            # fingers come down vertically at the end (a lateral sweep would push the cube)
            height = max(tcp[2] - grasp_z, 0.0)
            offset = float(np.clip(height - 0.04, 0.0, 0.08))
            aligned = abs(tcp[1] - cube[1] - offset) < 0.01 and abs(tcp[0] - cube[0]) < 0.01
            descend = 0.03 if aligned else 0.0
            target = np.array([cube[0], cube[1] + offset, grasp_z + max(height - descend, 0.0)])
            gripper_command = 0.0 if gripper > 0.05 else 1.0
        elif np.linalg.norm(xy_error) > 0.008 or tcp[2] > grasp_z + hover + 0.02:
            # go above the cube at hover height (descending only once aligned)
            target = np.array(
                [
                    cube[0],
                    cube[1],
                    max(grasp_z + hover, tcp[2] - 0.05)
                    if np.linalg.norm(xy_error) > 0.02
                    else grasp_z + hover,
                ]
            )
            gripper_command = 0.0 if gripper > 0.05 else 1.0
        else:
            target = np.array([cube[0], cube[1], grasp_z])
            gripper_command = 0.0 if gripper > 0.05 else 1.0
        move = np.clip((target - tcp) / self.step_size, -1.0, 1.0)
        return np.append(move, gripper_command).astype(np.float32)
