"""lerobot-conformal-wrap: turn an ACT or Diffusion checkpoint into a `conformal` one.

    lerobot-conformal-wrap --policy.path=outputs/train/act/checkpoints/last/pretrained_model \\
        --output_dir=outputs/conformal_act --conformal.alpha=0.1 \\
        --calibration.repo_id=me/demos --calibration.root=data/demos --calibration.episodes='[40,41,42]'

With a calibration dataset (episodes held out from training), q0 of every tracker is the
split-conformal quantile of the base's residuals on those frames; otherwise q0 =
--conformal.q0. The output directory is a lerobot checkpoint (config.json,
model.safetensors, processors) usable with --policy.path in lerobot-train, lerobot-eval and
lerobot-rollout.
"""


import logging
from dataclasses import dataclass, field
from pathlib import Path

import draccus
import numpy as np

from lerobot_conformal.policies.conformal.configuration_conformal import ConformalSettings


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


def wrap_checkpoint(cfg: WrapConfig):
    """Do the work of the CLI; returns (output_dir, policy, q0 dict or None)."""
    import lerobot_policy_conformal  # noqa: F401  (registers the conformal type)
    from lerobot_conformal.calibration import calibration_pairs
    from lerobot_conformal.policies.conformal.modeling_conformal import ConformalPolicy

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
    policy, preprocessor, postprocessor = ConformalPolicy.from_base_checkpoint(cfg.policy.path, cfg.conformal, cfg.device)
    q0 = None
    if cfg.calibration.repo_id is not None:
        if cfg.calibration.episodes is None:
            logging.warning("no --calibration.episodes: calibrating on every episode, which should be held out from training")
        preds, targets, valid = calibration_pairs(
            policy, preprocessor, cfg.calibration.repo_id, cfg.calibration.root, cfg.calibration.episodes, cfg.calibration.batch_size
        )
        q0 = policy.intervals.calibrate(preds, targets, valid)
        q0["frames"] = int(preds.shape[0])
    output_dir.mkdir(parents=True, exist_ok=True)
    policy.save_pretrained(output_dir)
    preprocessor.save_pretrained(output_dir)
    postprocessor.save_pretrained(output_dir)
    return output_dir, policy, q0


@draccus.wrap()
def main(cfg: WrapConfig) -> None:
    logging.basicConfig(level=logging.INFO)
    output_dir, policy, q0 = wrap_checkpoint(cfg)
    names = policy.intervals.group_names
    print(f"wrote conformal checkpoint (base {policy.config.base_type}) to {output_dir}")
    if q0 is None:
        print(f"q0 = {cfg.conformal.q0} for every tracker (no calibration dataset)")
        return
    print(f"q0 from {q0['frames']} held-out frames (alpha = {cfg.conformal.alpha}), per horizon step h:")
    signed_names = [g.name for g in policy.intervals.groups if g.kind == "signed"]
    norm_names = [g.name for g in policy.intervals.norm_groups]
    np.set_printoptions(precision=4, suppress=True)
    for h in range(q0["signed"].shape[0]):
        parts = [f"{n}: hi {q0['signed'][h, j, 0]:.4f} lo {q0['signed'][h, j, 1]:.4f}" for j, n in enumerate(signed_names)]
        parts += [f"{n}: radius {q0['norm'][h, j]:.4f}" for j, n in enumerate(norm_names)]
        print(f"  h={h}: " + "; ".join(parts))
    del names


if __name__ == "__main__":
    main()
