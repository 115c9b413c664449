"""Shift schedules: which strategy the expert uses, and where the scene is, per episode.

- none: the `before` strategy throughout;
- sudden: `before` until episode `at_episode`, `after` from then on;
- gradual: from `at_episode` the chance of `after` grows linearly to 1 over `duration`
  episodes (drawn per episode from a seeded generator: the same seed, the same sequence);
- environment: the strategy stays `before`; from `at_episode` the scene layout moves by
  `layout_offset` (dx of the goal, dy of goal and pillar) — the world drifts, not the expert.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

SHIFT_KINDS = ("none", "sudden", "gradual", "environment")


@dataclass
class ShiftSchedule:
    kind: str = "none"
    before: str = "left"
    after: str = "right"
    at_episode: int = 0
    duration: int = 10  # gradual only
    layout_offset: list[float] = field(default_factory=lambda: [0.0, 0.08])  # environment only
    seed: int = 0

    def __post_init__(self) -> None:
        if self.kind not in SHIFT_KINDS:
            raise ValueError(f"unknown shift kind {self.kind!r}; valid kinds: {list(SHIFT_KINDS)}")
        if self.at_episode < 0:
            raise ValueError(f"at_episode must be >= 0, got {self.at_episode}")
        if self.duration < 1:
            raise ValueError(f"duration must be >= 1, got {self.duration}")
        if len(self.layout_offset) != 2:
            raise ValueError(f"layout_offset must be [dx, dy], got {self.layout_offset}")

    def validate_strategies(self, valid: tuple[str, ...]) -> None:
        for name in (self.before, self.after):
            if name not in valid:
                raise ValueError(
                    f"unknown strategy {name!r} in the shift schedule; valid strategies: {list(valid)}"
                )

    def probability_after(self, episode: int) -> float:
        """Probability that `episode` uses the new strategy."""
        if self.kind == "sudden":
            return 1.0 if episode >= self.at_episode else 0.0
        if self.kind == "gradual":
            return float(np.clip((episode - self.at_episode + 1) / self.duration, 0.0, 1.0))
        return 0.0

    def strategy(self, episode: int) -> str:
        p = self.probability_after(episode)
        if p in (0.0, 1.0):
            return self.after if p == 1.0 else self.before
        draw = np.random.default_rng([self.seed, episode]).random()
        return self.after if draw < p else self.before

    def layout_offset_for(self, episode: int) -> tuple[float, float]:
        if self.kind == "environment" and episode >= self.at_episode:
            return float(self.layout_offset[0]), float(self.layout_offset[1])
        return 0.0, 0.0
