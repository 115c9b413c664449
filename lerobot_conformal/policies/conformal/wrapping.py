"""Turning a saved ACT or Diffusion checkpoint into a `conformal` one (lerobot-conformal-wrap).

With a calibration dataset (episodes held out from training), q0 of every tracker is the
split-conformal quantile of the base's residuals on those frames; otherwise q0 =
conformal.q0. The output directory is a lerobot checkpoint (config.json, model.safetensors,
processors) usable with --policy.path in lerobot-train, lerobot-eval and lerobot-rollout.
"""

import logging
from dataclasses import dataclass, field
from pathlib import Path

from lerobot_conformal.calibration import calibration_pairs
from lerobot_conformal.policies.conformal.configuration_conformal import ConformalSettings
from lerobot_conformal.policies.conformal.modeling_conformal import ConformalPolicy


@dataclass
class PolicyPath:
    path: str = ""  # a local checkpoint directory (pretrained_model/) of the base policy


@dataclass
class CalibrationSource:
    repo_id: str | None = None
    root: str | None = None
    episodes: list[int] | None = None  # held out from the base's training
    batch_size: int = 32


@dataclass
class WrapConfig:
    policy: PolicyPath = field(default_factory=PolicyPath)
    output_dir: Path | None = None
    conformal: ConformalSettings = field(default_factory=ConformalSettings)
    calibration: CalibrationSource = field(default_factory=CalibrationSource)
    device: str = "cpu"


def wrap_checkpoint(cfg: WrapConfig) -> tuple[Path, ConformalPolicy, dict | None]:
    """Wrap, calibrate and save; returns (output_dir, policy, q0 dict or None)."""
    if not cfg.policy.path:
        raise ValueError("--policy.path is required: the base ACT or Diffusion checkpoint directory")
    if not Path(cfg.policy.path).is_dir():
        raise FileNotFoundError(f"--policy.path={cfg.policy.path} is not a directory")
    if cfg.output_dir is None:
        raise ValueError("--output_dir is required")
    output_dir = Path(cfg.output_dir)
    if output_dir.exists() and any(output_dir.iterdir()):
        raise FileExistsError(f"--output_dir={output_dir} exists and is not empty")
    if cfg.calibration.repo_id is not None and cfg.conformal.spread != "none":
        raise ValueError(
            f"--calibration.* with --conformal.spread={cfg.conformal.spread}: the warm start is computed on raw residuals, "
            "the trackers follow residual / sigma. Calibrate with --conformal.spread=none, or give --conformal.q0"
        )
    policy, preprocessor, postprocessor = ConformalPolicy.from_base_checkpoint(
        cfg.policy.path, cfg.conformal, cfg.device
    )
    q0 = None
    if cfg.calibration.repo_id is not None:
        if cfg.calibration.episodes is None:
            logging.warning(
                "no --calibration.episodes: calibrating on every episode, which should be held out from training"
            )
        preds, targets, valid = calibration_pairs(
            policy,
            preprocessor,
            cfg.calibration.repo_id,
            cfg.calibration.root,
            cfg.calibration.episodes,
            cfg.calibration.batch_size,
        )
        q0 = policy.intervals.calibrate(preds, targets, valid)
        q0["frames"] = int(preds.shape[0])
    output_dir.mkdir(parents=True, exist_ok=True)
    policy.save_pretrained(output_dir)
    preprocessor.save_pretrained(output_dir)
    postprocessor.save_pretrained(output_dir)
    return output_dir, policy, q0


__all__ = ["CalibrationSource", "PolicyPath", "WrapConfig", "wrap_checkpoint"]
