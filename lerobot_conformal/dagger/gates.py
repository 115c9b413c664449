"""Gates: who decides, step by step, whether the robot asks for help (`--gate.type=NAME`).

Every gate sees the step (`StepContext`: the policy's prediction, its interval and u_t, the
observation) and, while the robot holds control, returns the robot's query probability p_r;
the loop combines it with the human's own intervention probability p_h (the same human for
every gate), flips the coins, and hands control to the expert. The expert keeps control for
at least `handover_steps`, then a switch the robot asked for lasts until the gate's own
`hand_back` rule fires (at most `max_segment` steps); a human's own intervention ends after
`handover_steps`.

Gate configs form a draccus choice registry, as lerobot's rollout strategies do: this module
has ConformalDAgger and the rules that need no model (human, random, never, always);
`baselines.py` adds the gates with trained models (safe, lazy, ensemble, thrifty).
"""

from __future__ import annotations

import abc
import json
import logging
import math
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any, ClassVar

import draccus
import numpy as np

logger = logging.getLogger(__name__)

RATE_STEP = 0.1  # --gate.target_rate's threshold step (log scale) per step of round 0
ROBOT_SOURCE = 1  # QuerySource.ROBOT (recording.QuerySource; not imported: gates stay free of datasets)


@dataclass
class StepContext:
    step: int  # control step within the episode
    observation: dict[str, Any]  # the policy's raw observation (before its preprocessor)
    batch: dict[str, Any]  # the preprocessed policy input
    prediction: np.ndarray  # the policy's action for this step, real units (D,)
    interval_lo: np.ndarray  # its interval (D,)
    interval_hi: np.ndarray
    uncertainty: float  # u_t
    policy: Any  # the ConformalPolicy

    @cached_property
    def features(self) -> np.ndarray:
        """The normalised state vector (F,) the gates' own models read."""
        return state_features(self.batch)[0]


STATE_KEYS = ("observation.state", "observation.environment_state")


def state_features(batch: dict) -> np.ndarray:
    """(B, F) float32: the normalised state vectors of a preprocessed policy batch (the last
    observation step when the policy stacks several)."""
    parts = []
    for key in STATE_KEYS:
        if key in batch:
            value = batch[key]
            value = value.detach().cpu().numpy() if hasattr(value, "detach") else np.asarray(value)
            if value.ndim == 3:  # (B, n_obs_steps, F)
                value = value[:, -1]
            parts.append(value.reshape(value.shape[0], -1))
    if not parts:
        raise ValueError(f"the policy input has none of {STATE_KEYS}: the gate's models need a state vector")
    return np.concatenate(parts, axis=1).astype(np.float32)


@dataclass
class GateSetup:
    """What a gate may use to prepare (once, before round 0) and refit (after each fine-tune)
    its models and thresholds."""

    policy: Any  # the ConformalPolicy as deployed next
    preprocessor: Any
    directory: Path  # the gate's own folder in the run (models, state)
    seed: int
    batch_size: int
    finetune_steps: int
    device: str = "cpu"
    # Held-out demos of the initial strategy (repo_id, root, episodes); None without demos.
    heldout_demos: tuple[str, Path, list[int]] | None = None
    # The base's training demos (repo_id, root, episodes) and the recipe that trained the
    # base (a lerobot PreTrainedConfig; None when the run started from --policy.path).
    train_demos: tuple[str, Path, list[int]] | None = None
    base_config: Any = None
    base_train_steps: int = 0
    member_cache: Path | None = None  # where ensemble members trained from scratch are cached
    # The run's training data (demos + intervened segments) and the fine-tune's episode weights.
    train_data: tuple[str, Path] | None = None
    episode_weights: np.ndarray | None = None
    round_index: int = -1  # the round just fine-tuned (-1: before round 0)


# --------------------------------------------------------------------------- configs
@dataclass
class GateConfig(draccus.ChoiceRegistry, abc.ABC):
    """Settings every gate shares. `--gate.type=NAME` picks the gate (default: conformal)."""

    p_h: float = (
        0.2  # probability per step that the (simulated) human steps in on their own (the paper's minimum)
    )
    handover_steps: int = 1  # once the expert takes over it keeps control at least this many steps
    max_segment: int = 50  # a switch the robot asked for ends after this many expert steps at the latest
    # Budget matching: set the gate's threshold during round 0 so that a share target_rate of
    # the robot's steps cross it (running quantile of the gate's score), then keep it.
    target_rate: float | None = None

    @property
    def type(self) -> str:
        return self.get_choice_name(self.__class__)

    @classmethod
    def default_choice_name(cls) -> str | None:
        return "conformal"  # `--gate.p_h=0.5` alone keeps the default gate

    def __post_init__(self) -> None:
        if not 0.0 <= self.p_h <= 1.0:
            raise ValueError(f"gate.p_h must be in [0, 1], got {self.p_h}")
        if self.handover_steps < 1:
            raise ValueError(f"gate.handover_steps must be >= 1, got {self.handover_steps}")
        if self.max_segment < self.handover_steps:
            raise ValueError(f"gate.max_segment must be >= gate.handover_steps, got {self.max_segment}")
        if self.target_rate is not None:
            if not 0.0 < self.target_rate < 1.0:
                raise ValueError(f"gate.target_rate must be in (0, 1) or null, got {self.target_rate}")
            if not self.has_threshold:
                raise ValueError(
                    f"gate.type={self.type} has no threshold to calibrate: leave gate.target_rate unset"
                )

    has_threshold: ClassVar[bool] = True
    needs_demos: ClassVar[bool] = False  # its models train on held-out demos of the base

    @abc.abstractmethod
    def build(self) -> Gate:
        """The gate this config describes."""


@GateConfig.register_subclass("conformal")
@dataclass
class ConformalGateConfig(GateConfig):
    """ConformalDAgger: ask when the IQT interval is wide. hard: p_r = 1[u_t > tau];
    soft: p_r = sigmoid((u_t - tau) / beta)."""

    rule: str = "hard"
    # tau: given here, else tau_scale x u_t of the warm-started intervals (what the policy's
    # uncertainty is on held-out demos of the strategy it learned), else the policy's own
    # --conformal.ask.tau. Resolved once at the start and saved in the policy's config.
    tau: float | None = None
    tau_scale: float | None = 3.0
    beta: float = 0.05

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.rule not in ("hard", "soft"):
            raise ValueError(f"gate.rule must be 'hard' or 'soft', got {self.rule!r}")
        if self.tau is not None and not self.tau >= 0:
            raise ValueError(f"gate.tau must be >= 0 or null, got {self.tau}")
        if self.tau_scale is not None and not self.tau_scale > 0:
            raise ValueError(f"gate.tau_scale must be > 0 or null, got {self.tau_scale}")
        if not self.beta > 0:
            raise ValueError(f"gate.beta must be > 0, got {self.beta}")

    @property
    def scales_warm_start(self) -> bool:
        return self.tau is None and self.tau_scale is not None and self.target_rate is None

    def build(self) -> Gate:
        return ConformalGate(self)


@GateConfig.register_subclass("human")
@dataclass
class HumanGateConfig(GateConfig):
    """HG-DAgger: the robot never asks; only the human steps in (the p_h coin)."""

    has_threshold: ClassVar[bool] = False

    def build(self) -> Gate:
        return FixedGate(self, 0.0)


@GateConfig.register_subclass("never")
@dataclass
class NeverGateConfig(GateConfig):
    """Behaviour cloning (the lower bound): nobody labels; p_h is forced to 0."""

    p_h: float = 0.0
    has_threshold: ClassVar[bool] = False

    def __post_init__(self) -> None:
        if self.p_h != 0.0:
            logger.warning("gate.type=never takes no labels at all: gate.p_h %s is set to 0", self.p_h)
            self.p_h = 0.0
        super().__post_init__()

    def build(self) -> Gate:
        return FixedGate(self, 0.0)


@GateConfig.register_subclass("always")
@dataclass
class AlwaysGateConfig(GateConfig):
    """Every step labelled (the upper bound on labels; plain DAgger with the expert acting)."""

    has_threshold: ClassVar[bool] = False

    def build(self) -> Gate:
        return FixedGate(self, 1.0)


@GateConfig.register_subclass("random")
@dataclass
class RandomGateConfig(GateConfig):
    """Ask with a fixed probability per step (the reference line of budget curves);
    --gate.target_rate, when given, is that probability."""

    rate: float = 0.1

    def __post_init__(self) -> None:
        super().__post_init__()
        if not 0.0 <= self.rate <= 1.0:
            raise ValueError(f"gate.rate must be in [0, 1], got {self.rate}")

    def build(self) -> Gate:
        return FixedGate(self, self.target_rate if self.target_rate is not None else self.rate)


# --------------------------------------------------------------------------- gates
class Gate(abc.ABC):
    """One gate's rule and state over a run. The loop calls, per step: `begin_step` (always),
    then `query_probability` while the robot holds control or `hand_back` after an expert
    step of a switch the robot asked for, then `end_step`; `on_episode_end` after each
    episode; `prepare` once before round 0 and `refit` after every fine-tune."""

    def __init__(self, config: GateConfig) -> None:
        self.config = config
        self.threshold: float | None = None  # the value its score is compared with
        self.extra_forward_passes = 0  # policy forward passes beyond the deployed policy's own
        self.round_index = 0

    @property
    def name(self) -> str:
        return self.config.type

    # -- lifecycle
    def prepare(self, setup: GateSetup) -> None:
        """Before round 0 (a new run): train models, set thresholds."""

    def refit(self, setup: GateSetup) -> None:
        """After the fine-tune of round setup.round_index: retrain on what the gate has seen."""

    def start_round(self, round_index: int) -> None:
        self.round_index = round_index

    # -- per step
    def begin_step(self, ctx: StepContext) -> None:
        """Every step, before any decision (models that must see every step run here)."""

    @abc.abstractmethod
    def query_probability(self, ctx: StepContext) -> float:
        """p_r for this step while the robot holds control, fixed before the coin flip."""

    def hand_back(self, ctx: StepContext, label: np.ndarray) -> bool:
        """After an expert step (its label given): give control back to the robot?"""
        return True

    def end_step(self, ctx: StepContext, executed: np.ndarray, label: np.ndarray | None, source: int) -> None:
        """The step is done: `executed` was applied, `label` is the expert's action if labelled.
        Subclasses that override it call it too (the budget calibration lives here)."""
        if self.config.target_rate is not None and self.round_index == 0:
            self.steer_rate(source == ROBOT_SOURCE)

    def on_episode_end(self, success: bool) -> None:
        """The episode is over (refit thresholds, clear per-episode state)."""

    def replan(self) -> None:
        """Control came back to the robot (the deployed policy replans; models with queues too)."""

    def write_rule(self, policy) -> None:
        """Make the policy's own config carry the gate's final rule, if it has one (called
        before the policy is saved as a round's checkpoint)."""

    # -- thresholds
    def crosses(self, score: float) -> bool:
        return self.threshold is not None and score > self.threshold

    def steer_rate(self, robot_labelled: bool) -> None:
        """--gate.target_rate, round 0: move the threshold so that the share of steps the robot
        has labelled (its switches included) tracks target_rate: up after a robot label, down
        otherwise (multiplicative: the scores are positive). Kept from round 1 on."""
        if self.threshold is not None:
            self.threshold *= math.exp(
                RATE_STEP * ((1.0 if robot_labelled else 0.0) - self.config.target_rate)
            )

    # -- persistence (the loop saves after every episode and restores on --resume)
    def state(self) -> dict[str, Any]:
        """Small JSON-able state; `arrays` holds what grows with the run."""
        return {"threshold": self.threshold, "extra_forward_passes": self.extra_forward_passes}

    def arrays(self) -> dict[str, np.ndarray]:
        return {}

    def load_state(self, state: dict[str, Any], arrays: dict[str, np.ndarray]) -> None:
        self.threshold = state.get("threshold")
        self.extra_forward_passes = int(state.get("extra_forward_passes", 0))

    def save(self, directory: Path) -> None:
        directory.mkdir(parents=True, exist_ok=True)
        with open(directory / "gate_memory.tmp.npz", "wb") as f:
            np.savez(f, **self.arrays())
        (directory / "gate_memory.tmp.npz").replace(directory / "gate_memory.npz")
        tmp = directory / "gate_state.json.tmp"
        tmp.write_text(json.dumps(self.state(), default=float))
        tmp.replace(directory / "gate_state.json")

    def load(self, directory: Path) -> None:
        path = directory / "gate_state.json"
        if not path.exists():
            raise FileNotFoundError(f"{path} is missing: the gate's state was not saved with this run")
        with np.load(directory / "gate_memory.npz") as memory:
            arrays = {k: memory[k] for k in memory.files}
        self.load_state(json.loads(path.read_text()), arrays)


class FixedGate(Gate):
    """A constant p_r: 0 (human, never), 1 (always), a rate (random)."""

    def __init__(self, config: GateConfig, p_r: float) -> None:
        super().__init__(config)
        self.p_r = float(p_r)

    def query_probability(self, ctx: StepContext) -> float:
        return self.p_r

    def steer_rate(self, robot_labelled: bool) -> None:
        """random asks with p_r = target_rate exactly: nothing to steer."""


class ConformalGate(Gate):
    """ConformalDAgger (see ConformalGateConfig); its threshold is tau, on u_t."""

    config: ConformalGateConfig

    def prepare(self, setup: GateSetup) -> None:
        """tau, once: --gate.tau, else tau_scale x the warm-start u_t, else the checkpoint's own
        ask.tau (--gate.target_rate then steers it through round 0)."""
        cfg = self.config
        u0 = setup.policy.intervals.uncertainty_at(0, setup.policy.config.conformal.uncertainty)
        if cfg.tau is not None:
            self.threshold = float(cfg.tau)
        elif cfg.tau_scale is not None and u0 > 0:
            self.threshold = float(cfg.tau_scale * u0)
            logger.info(
                "tau = %.4f (gate.tau_scale %.2f x warm-start u_t %.4f)", self.threshold, cfg.tau_scale, u0
            )
        elif cfg.scales_warm_start:
            raise ValueError(
                f"gate.tau_scale={cfg.tau_scale} sets tau relative to the warm-started interval width, but the "
                f"policy has none (u_t = {u0}: no split-conformal calibration). Keep --policy.calibration_demos > 0 "
                "for a fresh base, wrap a checkpoint with `lerobot-conformal-wrap --calibration.repo_id=...`, or "
                "give the threshold directly: --gate.tau=<width>"
            )
        else:
            self.threshold = float(setup.policy.config.conformal.ask.tau)
        self.write_rule(setup.policy)

    def write_rule(self, policy) -> None:
        """The policy's own ask rule follows the gate (a saved checkpoint then asks the same way)."""
        ask = policy.config.conformal.ask
        ask.rule, ask.beta = self.config.rule, self.config.beta
        if self.threshold is not None:
            ask.tau = self.threshold

    def query_probability(self, ctx: StepContext) -> float:
        u = float(ctx.uncertainty)
        if self.config.rule == "hard":
            return 1.0 if self.crosses(u) else 0.0
        z = (u - self.threshold) / self.config.beta
        return 1.0 / (1.0 + math.exp(-z)) if z > -700 else 0.0


def gate_names() -> list[str]:
    """Every registered gate (the dagger package registers baselines.py's on import)."""
    return sorted(GateConfig.get_known_choices())


def make_gate(config: GateConfig) -> Gate:
    return config.build()
