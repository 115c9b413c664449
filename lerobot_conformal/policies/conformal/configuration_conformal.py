"""ConformalConfig: a LeRobot policy config (type `conformal`) that wraps a base policy.

The base policy's config is stored as a plain dict (draccus-encoded) plus its type name:
a field typed `PreTrainedConfig` saves, but `PreTrainedConfig.from_pretrained` then recurses
forever in draccus (lerobot 0.6.1). Everything lerobot asks a policy config for (features,
delta indices, optimizer and scheduler presets, normalization) is answered by the base.
"""

from __future__ import annotations

import copy
import json
from dataclasses import dataclass, field
from typing import Any

import draccus
from lerobot.configs import PreTrainedConfig
from lerobot.configs.types import NormalizationMode
from lerobot.optim import LRSchedulerConfig, OptimizerConfig

from lerobot_conformal.intervals import SCORE_KINDS, ScoreGroup, UncertaintySpec
from lerobot_conformal.iqt import SCHEDULES

ASK_RULES = ("hard", "soft")
SPREADS = ("none", "samples", "overlap")

# Which lerobot extra provides each base policy type, for a clear error when it is missing.
BASE_EXTRAS = {"act": None, "diffusion": "diffusion", "smolvla": "smolvla", "pi0": "pi", "pi05": "pi"}


@dataclass
class AskRule:
    """When the robot asks for help, from u_t (read by the deployment loop's conformal gate).

    hard: p_r = 1 if u_t > tau else 0.   soft: p_r = sigmoid((u_t - tau) / beta).
    """

    rule: str = "hard"
    tau: float = 0.1
    beta: float = 0.02

    def __post_init__(self) -> None:
        if self.rule not in ASK_RULES:
            raise ValueError(f"ask rule must be one of {ASK_RULES}, got {self.rule!r}")
        if not self.tau >= 0:
            raise ValueError(f"tau must be >= 0, got {self.tau}")
        if not self.beta > 0:
            raise ValueError(f"beta must be > 0, got {self.beta}")


@dataclass
class ConformalSettings:
    """IQT and interval settings: `--policy.conformal.*` in lerobot's scripts, `--conformal.*`
    in lerobot-conformal-wrap."""

    alpha: float = 0.1  # target miscoverage of every interval
    lr: float = 0.05  # IQT learning rate (scale-free with a window)
    window: int | None = 100  # k of the scale-free step; None: a fixed step lr
    schedule: str = "constant"  # or "decaying"
    p_min: float = 1e-3  # label probabilities are clamped below by this
    # Score groups of action dims; empty: every dim its own signed pair.
    score_groups: list[ScoreGroup] = field(default_factory=list)
    horizon: int | None = None  # tracked horizon steps; None: the base's whole chunk
    q0: float = 0.0  # warm start of every tracker (lerobot-conformal-wrap calibrates per tracker)
    uncertainty: UncertaintySpec = field(default_factory=UncertaintySpec)
    ask: AskRule = field(default_factory=AskRule)
    # Beyond the paper, off by default: normalised scores s / sigma(o_t) with a cheap
    # state-dependent spread, and intervals pred +- q * sigma. "samples": the std of
    # `spread_samples` seeded samples of a Diffusion policy, drawn in one batched call;
    # "overlap": the std of the predictions that overlapping earlier chunks made for the
    # same future step (ACT with n_action_steps < chunk_size). sigma is floored at
    # `spread_floor` (real action units).
    spread: str = "none"
    spread_samples: int = 8
    spread_floor: float = 0.01

    def __post_init__(self) -> None:
        if not 0 < self.alpha < 1:
            raise ValueError(f"conformal.alpha must be in (0, 1), got {self.alpha}")
        if not self.lr > 0:
            raise ValueError(f"conformal.lr must be > 0, got {self.lr}")
        if self.schedule not in SCHEDULES:
            raise ValueError(f"conformal.schedule must be one of {SCHEDULES}, got {self.schedule!r}")
        if self.window is not None and self.window < 1:
            raise ValueError(f"conformal.window must be >= 1 or None, got {self.window}")
        if not 0 < self.p_min <= 1:
            raise ValueError(f"conformal.p_min must be in (0, 1], got {self.p_min}")
        if self.horizon is not None and self.horizon < 1:
            raise ValueError(f"conformal.horizon must be >= 1, got {self.horizon}")
        if self.spread not in SPREADS:
            raise ValueError(f"conformal.spread must be one of {SPREADS}, got {self.spread!r}")
        if self.spread_samples < 2:
            raise ValueError(f"conformal.spread_samples must be >= 2, got {self.spread_samples}")
        if not self.spread_floor > 0:
            raise ValueError(f"conformal.spread_floor must be > 0, got {self.spread_floor}")
        # draccus hands nested dicts through when decoding from JSON in some paths.
        self.score_groups = [g if isinstance(g, ScoreGroup) else ScoreGroup(**g) for g in self.score_groups]
        for g in self.score_groups:
            if g.kind not in SCORE_KINDS:
                raise ValueError(f"score group {g.name!r}: kind must be one of {SCORE_KINDS}")


@PreTrainedConfig.register_subclass("conformal")
@dataclass
class ConformalConfig(PreTrainedConfig):
    """A base LeRobot policy plus IQT prediction intervals around its actions."""

    base_type: str = ""  # registered type of the base policy, e.g. "act" or "diffusion"
    base_config: dict[str, Any] = field(default_factory=dict)  # draccus.encode of its config
    base_path: str | None = None  # the checkpoint it was wrapped from (for the record)
    conformal: ConformalSettings = field(default_factory=ConformalSettings)
    # Copied from the base at construction; a field because lerobot-train reads it.
    normalization_mapping: dict[str, NormalizationMode] = field(default_factory=dict)

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.base_type:
            raise ValueError(
                "a conformal policy needs a base policy: create one with `lerobot-conformal-wrap "
                "--policy.path=<ACT or Diffusion checkpoint>` or ConformalConfig.from_base(...)"
            )
        decoded = self._decode_base()  # validates base_type and base_config
        object.__setattr__(
            self, "_base_cache", (json.dumps(self.base_config, sort_keys=True, default=str), decoded)
        )
        if self.n_obs_steps == 1:  # lerobot's default: the base's own setting wins
            self.n_obs_steps = decoded.n_obs_steps
        base = self.base
        if not self.normalization_mapping:
            self.normalization_mapping = dict(base.normalization_mapping)
        if not self.input_features:
            self.input_features = copy.deepcopy(base.input_features)
        if not self.output_features:
            self.output_features = copy.deepcopy(base.output_features)
        self.check_base_settings()

    def __setattr__(self, name: str, value: Any) -> None:
        super().__setattr__(name, value)
        if name == "base_config":
            object.__setattr__(self, "_base_cache", None)  # a new base config: decode anew

    def check_base_settings(self) -> None:
        """Refuse base settings the intervals cannot follow, with what to change."""
        base = self.base
        executed = int(getattr(base, "n_action_steps", 1) or 1)
        if self.conformal.horizon is not None and self.conformal.horizon < executed:
            raise ValueError(
                f"conformal.horizon={self.conformal.horizon} is below the base's n_action_steps={executed}: the policy "
                f"would execute chunk rows that have no interval. Set conformal.horizon >= {executed} (or leave it unset "
                "to track the whole chunk), or lower the base's n_action_steps (in lerobot's scripts: "
                f"--policy.base_config='{{\"n_action_steps\": {self.conformal.horizon}}}')"
            )
        if getattr(base, "temporal_ensemble_coeff", None) is not None:
            raise ValueError(
                "the base ACT uses temporal ensembling (temporal_ensemble_coeff is set): it executes a weighted mean of "
                "overlapping chunks, not the chunk rows the intervals are built around. Turn it off (in lerobot's "
                "scripts: --policy.base_config='{\"temporal_ensemble_coeff\": null}'; for lerobot-conformal-wrap, "
                "in the checkpoint's config.json) and use n_action_steps, or conformal.spread=overlap for a "
                "state-dependent spread"
            )

    @classmethod
    def from_base(
        cls, base: PreTrainedConfig, base_path: str | None = None, **kwargs: Any
    ) -> ConformalConfig:
        """Wrap an existing base policy config."""
        return cls(
            base_type=base.type,
            base_config=draccus.encode(base),
            base_path=base_path,
            device=base.device,
            input_features=copy.deepcopy(base.input_features),
            output_features=copy.deepcopy(base.output_features),
            **kwargs,
        )

    @property
    def base(self) -> PreTrainedConfig:
        """The base policy's config: decoded from base_config (cached while its content is
        unchanged), then given (copies of) the wrapper's current device, input and output
        features, normalization mapping and n_obs_steps on every read.
        lerobot's make_policy assigns features (and a user or lerobot-train the device)
        after the config was built; the base, its processors and the wrapper must all see
        the same values. Base-only settings go in base_config."""
        key = json.dumps(self.base_config, sort_keys=True, default=str)
        cached = getattr(self, "_base_cache", None)
        if cached is not None and cached[0] == key:
            base = cached[1]
        else:
            base = self._decode_base()
            object.__setattr__(self, "_base_cache", (key, base))
        if self.device is not None:
            base.device = self.device
        if self.input_features is not None:
            base.input_features = dict(self.input_features)
        if self.output_features is not None:
            base.output_features = dict(self.output_features)
        if self.normalization_mapping:
            base.normalization_mapping = dict(self.normalization_mapping)
        if self.n_obs_steps:
            base.n_obs_steps = self.n_obs_steps
        return base

    def _decode_base(self) -> PreTrainedConfig:
        known = PreTrainedConfig.get_known_choices()
        if self.base_type not in known:
            import lerobot.policies  # noqa: F401  (registers lerobot's own types when nothing else has)

            known = PreTrainedConfig.get_known_choices()
        if self.base_type not in known:
            extra = BASE_EXTRAS.get(self.base_type)
            hint = f" (install it with `pip install 'lerobot[{extra}]'`)" if extra else ""
            choices = sorted(set(known) - {"conformal"})
            raise ValueError(
                f"base policy type {self.base_type!r} is not available{hint}; known types: {choices}"
            )
        if self.base_type == "conformal":
            raise ValueError("a conformal policy cannot wrap another conformal policy")
        config_cls = PreTrainedConfig.get_choice_class(self.base_type)
        encoded = {k: v for k, v in self.base_config.items() if k != "type"}
        return draccus.decode(config_cls, encoded)

    @property
    def chunk_length(self) -> int:
        """Rows of the chunk the base's predict_action_chunk returns."""
        base = self.base
        if self.base_type == "diffusion":
            return int(base.n_action_steps)
        return int(getattr(base, "chunk_size", getattr(base, "n_action_steps", 1)))

    @property
    def tracked_horizon(self) -> int:
        return min(self.conformal.horizon or self.chunk_length, self.chunk_length)

    # Everything lerobot's scripts ask of a policy config: the base's answer.
    @property
    def observation_delta_indices(self) -> list | None:
        return self.base.observation_delta_indices

    @property
    def action_delta_indices(self) -> list | None:
        return self.base.action_delta_indices

    @property
    def reward_delta_indices(self) -> list | None:
        return self.base.reward_delta_indices

    def get_optimizer_preset(self) -> OptimizerConfig:
        return self.base.get_optimizer_preset()

    def get_scheduler_preset(self) -> LRSchedulerConfig | None:
        return self.base.get_scheduler_preset()

    def validate_features(self) -> None:
        self.base.validate_features()
