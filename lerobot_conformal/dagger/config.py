"""Configuration of `lerobot-conformal-dagger` (draccus: `--flag=value`, `--config_path`)."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

from lerobot_conformal.dagger.gates import ConformalGateConfig, GateConfig
from lerobot_conformal.envs.shifts import ShiftSchedule
from lerobot_conformal.intervals import ScoreGroup
from lerobot_conformal.policies.conformal.configuration_conformal import AskRule, ConformalSettings
from lerobot_conformal.recording import DatasetTarget

logger = logging.getLogger(__name__)

BASE_TYPES = ("act", "diffusion")
RECORD_MODES = ("all", "intervened")


@dataclass
class PolicySource:
    """The policy to deploy: a checkpoint (`--policy.path`, a base ACT/Diffusion one is
    wrapped, a conformal one used as is), or a fresh base trained on expert demos of the
    shift schedule's first strategy."""

    path: str | None = None
    type: str = "act"  # base type trained when no path is given
    demos: int = 200  # expert demos to train it on
    # DART noise injected while recording them (lerobot-conformal-demos --noise): the demos then
    # show how to recover from small deviations, the states the policy reaches in closed loop.
    demo_noise: float = 0.3
    calibration_demos: int = 10  # extra held-out demos for the split-conformal warm start (0: none)
    train_steps: int = 2000
    lr: float = 3e-4  # optimizer lr of a fresh base (lerobot's presets suit their large defaults)
    # Base config overrides for a fresh base (small, CPU-friendly defaults).
    chunk_size: int = 10
    n_action_steps: int = 1
    dim_model: int = 64
    horizon: int = 16  # diffusion only
    device: str = "cpu"
    # Cache the fresh base's demos and checkpoint here, keyed by what determines them, and
    # reuse them in later runs (benchmarks, sweeps); None: train inside output_dir.
    cache_dir: str | None = None

    def __post_init__(self) -> None:
        if self.type not in BASE_TYPES:
            raise ValueError(f"policy.type must be one of {BASE_TYPES}, got {self.type!r}")
        for name in ("demos", "train_steps", "chunk_size", "n_action_steps", "dim_model"):
            if getattr(self, name) < 1:
                raise ValueError(f"policy.{name} must be >= 1, got {getattr(self, name)}")
        if not self.demo_noise >= 0:
            raise ValueError(f"policy.demo_noise must be >= 0, got {self.demo_noise}")
        if self.calibration_demos < 0:
            raise ValueError(f"policy.calibration_demos must be >= 0, got {self.calibration_demos}")


# Nested configs carry their defaults as class defaults: draccus builds a nested dataclass
# from its class when any of its fields is given on the command line, so a default_factory
# that sets other values would be silently dropped.
@dataclass
class ExpertShift(ShiftSchedule):
    kind: str = "sudden"
    before: str = "left"
    after: str = "right"
    at_episode: int = 40  # round 2 of 20-episode rounds


@dataclass
class DeploymentConformal(ConformalSettings):
    # Both worlds act with xyz steps in dims 0-2 (a metre-like group: one ball) and one more
    # dim (yaw or gripper) on its own; u_t reads the position group (docs/method.md).
    score_groups: list[ScoreGroup] = field(
        default_factory=lambda: [ScoreGroup("position", [0, 1, 2], "norm"), ScoreGroup("dim3", [3], "signed")]
    )
    # The library default: quiet in distribution with p_h = 0.2, a false alarm from one rare
    # label lasts a few steps, and the interval still widens within the first shifted round
    # (scripts/bench_asking.py and the runs in docs/dagger.md).
    lr: float = 0.05


@dataclass
class DeploymentDataset(DatasetTarget):
    repo_id: str = "local/conformal_dagger"


@dataclass
class DaggerConfig:
    world: str = "conformal_reach"
    images: bool = False
    shift: ExpertShift = field(default_factory=ExpertShift)
    policy: PolicySource = field(default_factory=PolicySource)
    conformal: DeploymentConformal = field(default_factory=DeploymentConformal)
    gate: GateConfig = field(default_factory=ConformalGateConfig)
    rounds: int = 6
    episodes_per_round: int = 20
    finetune_steps: int = 400
    batch_size: int = 32
    # Fine-tuning samples a training episode with weight finetune_recency ** (its age in
    # rounds; demos are round -1): 1 = uniform over all frames; < 1 favours recent labels.
    finetune_recency: float = 0.3
    # Every recalibration_every-th deployment episode of a round is held out of that round's
    # fine-tune (all its labelled frames), and re-warm-starts the trackers of the fine-tuned
    # policy (split conformal on fresh data), if every tracked horizon step has at least
    # recalibration_min_pairs held-out pairs. 0: off (the IQT state carries over unchanged,
    # as in the paper).
    recalibration_every: int = 5
    recalibration_min_pairs: int = 20
    # Gate-off evaluation episodes (fixed seeds, the same every round) of the initial policy
    # and after every fine-tune, scored against the expert of the round; 0: none.
    eval_episodes: int = 10
    dataset: DeploymentDataset = field(default_factory=DeploymentDataset)
    record: str = "all"  # "all" frames, or only the "intervened" segments
    output_dir: Path = Path("outputs/dagger")
    seed: int = 0
    resume: bool = False
    viz: str = "none"  # rerun: "none", "save" (an .rrd in output_dir), "spawn", "connect"
    display_ip: str | None = None
    display_port: int = 9876

    def __post_init__(self) -> None:
        if self.rounds < 1 or self.episodes_per_round < 1:
            raise ValueError(
                f"rounds and episodes_per_round must be >= 1, got {self.rounds}, {self.episodes_per_round}"
            )
        if self.finetune_steps < 0:
            raise ValueError(f"finetune_steps must be >= 0, got {self.finetune_steps}")
        if not 0 < self.finetune_recency <= 1:
            raise ValueError(f"finetune_recency must be in (0, 1], got {self.finetune_recency}")
        if self.recalibration_every < 0 or self.recalibration_every == 1:
            raise ValueError(f"recalibration_every must be 0 (off) or >= 2, got {self.recalibration_every}")
        if self.recalibration_every and self.conformal.spread != "none":
            raise ValueError("recalibration_every > 0 re-warm-starts raw-score trackers; with --conformal.spread "
                             f"{self.conformal.spread!r} (normalised scores) set --recalibration_every=0")  # fmt: skip
        if self.recalibration_min_pairs < 1:
            raise ValueError(f"recalibration_min_pairs must be >= 1, got {self.recalibration_min_pairs}")
        if self.eval_episodes < 0:
            raise ValueError(f"eval_episodes must be >= 0, got {self.eval_episodes}")
        if self.record not in RECORD_MODES:
            raise ValueError(f"record must be one of {RECORD_MODES}, got {self.record!r}")
        if self.gate.type == "conformal" and self.gate.scales_warm_start and self.conformal.spread != "none":
            raise ValueError(
                f"gate.tau_scale with --conformal.spread={self.conformal.spread}: the warm start it scales is in raw "
                "units, the normalised intervals are not. Give the threshold: --gate.tau=<width>"
            )
        if (
            self.gate.type == "conformal"
            and self.gate.scales_warm_start
            and self.policy.path is None
            and self.policy.calibration_demos == 0
        ):
            raise ValueError(
                "gate.tau_scale sets tau relative to the split-conformal warm start, which needs held-out demos: "
                "keep --policy.calibration_demos > 0, or give the threshold: --gate.tau=<width>"
            )
        if self.gate.needs_demos and (self.policy.path is not None or self.policy.calibration_demos == 0):
            raise ValueError(
                f"gate.type={self.gate.type} trains its models on the fresh base's demos and held-out demos: "
                "it needs no --policy.path and --policy.calibration_demos > 0"
            )
        if self.conformal.ask != AskRule():
            raise ValueError(
                "the deployment's ask rule is the gate's: use --gate.tau, --gate.tau_scale, --gate.rule and "
                "--gate.beta, not --conformal.ask.* (the gate writes its rule into the policy it deploys)"
            )
        if self.viz not in ("none", "save", "spawn", "connect"):
            raise ValueError(f"viz must be one of none, save, spawn, connect; got {self.viz!r}")
        if self.viz == "connect" and not self.display_ip:
            raise ValueError("viz=connect needs --display_ip (and --display_port)")
        self.output_dir = Path(self.output_dir).resolve()  # state.json's paths work from any directory

    @property
    def total_episodes(self) -> int:
        return self.rounds * self.episodes_per_round

    def regime(self, round_index: int) -> tuple[str, tuple[float, float]]:
        """The expert strategy and scene layout a round is scored against: those of its
        first episode (round == rounds: the last episode's, for the final evaluation); a
        gradual drift counts as shifted once the new strategy is at least as likely."""
        episode = min(round_index * self.episodes_per_round, self.total_episodes - 1)
        if round_index >= self.rounds:
            episode = self.total_episodes - 1
        shift = self.shift
        strategy = shift.after if shift.probability_after(episode) >= 0.5 else shift.before
        return strategy, shift.layout_offset_for(episode)


SHARED_GATE_FLAGS = ("type", "p_h", "handover_steps", "max_segment", "target_rate")


def retarget_gate(argv: list[str]) -> list[str]:
    """`--config_path=<yaml> --gate.type=NAME` with a file written for another gate: drop the
    file's settings of that other gate (keeping the ones every gate shares, p_h, ...) so that
    any gate runs on any config; returns the arguments to parse (a temporary config file in
    place of the original when something was dropped)."""
    import tempfile

    import yaml

    def value(flag: str) -> tuple[int, str] | None:
        for i, arg in enumerate(argv):
            if arg.startswith(flag + "="):
                return i, arg.split("=", 1)[1]
            if arg == flag and i + 1 < len(argv):
                return i, argv[i + 1]
        return None

    path, gate = value("--config_path"), value("--gate.type")
    if path is None or gate is None:
        return argv
    raw = yaml.safe_load(Path(path[1]).read_text()) or {}
    section = raw.get("gate") or {}
    if section.get("type", "conformal") == gate[1]:
        return argv
    dropped = sorted(k for k in section if k not in SHARED_GATE_FLAGS)
    if not dropped:
        return argv
    logger.warning("--gate.type=%s: ignoring the %s gate's settings in %s: %s", gate[1], section.get("type", "conformal"),
                   path[1], ", ".join(dropped))  # fmt: skip
    raw["gate"] = {k: v for k, v in section.items() if k in SHARED_GATE_FLAGS}
    raw["gate"]["type"] = gate[1]
    handle = tempfile.NamedTemporaryFile("w", suffix=".yaml", prefix="retargeted_", delete=False)
    yaml.safe_dump(raw, handle)
    handle.close()
    out = [
        a
        for i, a in enumerate(argv)
        if not (i == path[0] or (argv[path[0]] == "--config_path" and i == path[0] + 1))
    ]
    return [*out, f"--config_path={handle.name}"]
