"""Gates: who decides, step by step, whether the robot asks for help.

A gate sees the step's information (`StepContext`: prediction, interval, u_t, observation)
and returns the robot's query probability p_r in [0, 1]; the loop combines it with the
human's own intervention probability p_h, flips the coins, and tells the gate when a label
arrived. Baselines (EnsembleDAgger, SafeDAgger, LazyDAgger, ThriftyDAgger, Random) implement
the same three methods.
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from lerobot_conformal.policies.conformal.configuration_conformal import AskRule


@dataclass
class StepContext:
    step: int  # control step within the episode
    observation: dict[str, Any]  # the raw env observation
    batch: dict[str, Any]  # the preprocessed policy input
    prediction: np.ndarray  # the policy's action for this step, real units (D,)
    interval_lo: np.ndarray  # its interval (D,)
    interval_hi: np.ndarray
    uncertainty: float  # u_t
    policy: Any  # the ConformalPolicy (for gates that need more, e.g. ensembles)


class Gate(abc.ABC):
    name: str = "gate"

    @abc.abstractmethod
    def query_probability(self, ctx: StepContext) -> float:
        """p_r for this step, fixed before the coin flip."""

    def on_label(self, ctx: StepContext, label: np.ndarray) -> None:
        """A label (the expert's action) arrived for this step."""

    def on_episode_end(self) -> None:
        """The episode is over (refit thresholds, clear state)."""


class ConformalGate(Gate):
    """ConformalDAgger: ask when the IQT interval is wide.

    hard: p_r = 1 if u_t > tau else 0;  soft: p_r = sigmoid((u_t - tau) / beta).
    """

    name = "conformal"

    def __init__(self, rule: AskRule) -> None:
        self.rule = rule

    def query_probability(self, ctx: StepContext) -> float:
        u = float(ctx.uncertainty)
        if self.rule.rule == "hard":
            return 1.0 if u > self.rule.tau else 0.0
        z = (u - self.rule.tau) / self.rule.beta
        return 1.0 / (1.0 + math.exp(-z)) if z > -700 else 0.0


class HumanGate(Gate):
    """HG-DAgger: the robot never asks; only the human steps in (p_h, a key or a pedal)."""

    name = "human"

    def query_probability(self, ctx: StepContext) -> float:
        return 0.0


GATE_TYPES = ("conformal", "human")


def make_gate(kind: str, rule: AskRule) -> Gate:
    if kind == "conformal":
        return ConformalGate(rule)
    if kind == "human":
        return HumanGate()
    raise ValueError(f"unknown gate {kind!r}; valid gates: {list(GATE_TYPES)}")
