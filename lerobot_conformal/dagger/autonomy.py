"""Autonomous evaluation: the policy alone (no gate, no labels) on a fixed set of episodes,
scored against the expert of the moment.

This is what the deployment loop is for: after each fine-tune, how well does the robot do the
task on its own, and does it do it the way the expert currently does? For every episode:

- success (the world's own criterion);
- the strategy it followed: the expert strategy whose path, from the same start, is nearest
  to the robot's path (symmetric mean nearest-point distance between effector paths, so a
  slower or faster robot on the same route still matches);
- action error: L2 between the policy's action and the current expert's action in every
  state the robot visited.

The episode seeds are the same every time it is called with the same `seed`, so rounds are
compared on identical starts. The IQT state is not touched (no observe() call).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from lerobot_conformal.envs.worlds import World
from lerobot_conformal.recording import observation_frame, policy_batch

EVAL_SEED_BASE = 50_000_000  # far from deployment (seed * 100_003 + k) and demo seeds


def path_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Symmetric mean nearest-point distance between two paths (N, 3) and (M, 3)."""
    d = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=-1)
    return float(0.5 * (d.min(axis=1).mean() + d.min(axis=0).mean()))


class AutonomyEvaluator:
    """Runs gate-off episodes; caches each strategy's reference path per start."""

    def __init__(self, world: World, env, episodes: int, seed: int, images: bool = False) -> None:
        self.world = world
        self.env = env
        self.episodes = int(episodes)
        self.seeds = [EVAL_SEED_BASE + 1000 * int(seed) + i for i in range(self.episodes)]
        self.images = images
        self._references: dict[tuple, np.ndarray] = {}

    def reference_path(self, strategy: str, seed: int, layout: tuple[float, float]) -> np.ndarray:
        key = (strategy, seed, layout)
        if key not in self._references:
            world, env = self.world, self.env
            expert = world.make_expert(strategy)
            obs, _ = world.reset(env, seed, layout)
            path = []
            for _ in range(world.max_steps):
                state, _ = world.state_observation(env, obs)
                path.append(world.effector_position(state))
                obs, _, terminated, truncated, _ = env.step(expert.act(world.expert_observation(env, obs)))
                if terminated or truncated:
                    break
            self._references[key] = np.array(path)
        return self._references[key]

    def followed_strategy(self, path: np.ndarray, seed: int, layout: tuple[float, float]) -> str:
        distances = {
            s: path_distance(path, self.reference_path(s, seed, layout)) for s in self.world.strategies
        }
        return min(distances, key=distances.get)

    @torch.no_grad()
    def evaluate(
        self, policy, preprocessor, postprocessor, strategy: str, layout: tuple[float, float]
    ) -> dict[str, Any]:
        """Success rate, current-strategy rate and mean action error over the fixed episodes."""
        if self.episodes == 0:
            return {"episodes": 0, "success_rate": None, "current_strategy_rate": None, "action_error": None}
        world, env = self.world, self.env
        expert = world.make_expert(strategy)
        successes, followed, errors = [], [], []
        for seed in self.seeds:
            for reference in world.strategies:  # reference paths first: they step the env
                self.reference_path(reference, seed, layout)
            obs, _ = world.reset(env, seed, layout)
            policy.reset()
            torch.manual_seed(seed)  # Diffusion's samples: the same evaluation whatever ran before
            path, info = [], {}
            for _ in range(world.max_steps):
                observation = observation_frame(world, env, obs, self.images)
                action = (
                    postprocessor(policy.select_action(preprocessor(policy_batch(observation))))[0]
                    .cpu()
                    .numpy()
                )
                expert_action = np.asarray(expert.act(world.expert_observation(env, obs)), dtype=np.float64)
                errors.append(float(np.linalg.norm(action.astype(np.float64) - expert_action)))
                path.append(world.effector_position(observation["observation.state"]))
                obs, _, terminated, truncated, info = env.step(action.astype(np.float32))
                if terminated or truncated:
                    break
            successes.append(world.success(info))
            followed.append(self.followed_strategy(np.array(path), seed, layout) == strategy)
        policy.reset()
        return {
            "episodes": self.episodes,
            "strategy": strategy,
            "success_rate": float(np.mean(successes)),
            "current_strategy_rate": float(np.mean(followed)),
            "action_error": float(np.mean(errors)),
        }
