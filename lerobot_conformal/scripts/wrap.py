"""lerobot-conformal-wrap: turn an ACT or Diffusion checkpoint into a `conformal` one.

    lerobot-conformal-wrap --policy.path=outputs/train/act/checkpoints/last/pretrained_model \\
        --output_dir=outputs/conformal_act --conformal.alpha=0.1 \\
        --calibration.repo_id=me/demos --calibration.root=data/demos --calibration.episodes='[40,41,42]'

With a calibration dataset (episodes held out from training), q0 of every tracker is the
split-conformal quantile of the base's residuals on those frames; otherwise q0 =
--conformal.q0. The output directory is a lerobot checkpoint (config.json,
model.safetensors, processors) usable with --policy.path in lerobot-train, lerobot-eval and
lerobot-rollout. The work is done by lerobot_conformal.policies.conformal.wrapping.
"""

import logging

import draccus
import numpy as np

from lerobot_conformal.policies.conformal.wrapping import WrapConfig, wrap_checkpoint
from lerobot_conformal.scripts._cli import run_readably


def main() -> None:
    run_readably(run)


@draccus.wrap()
def run(cfg: WrapConfig) -> None:
    logging.basicConfig(level=logging.INFO)
    output_dir, policy, q0 = wrap_checkpoint(cfg)
    print(f"wrote conformal checkpoint (base {policy.config.base_type}) to {output_dir}")
    if q0 is None:
        print(f"q0 = {cfg.conformal.q0} for every tracker (no calibration dataset)")
        return
    print(f"q0 from {q0['frames']} held-out frames (alpha = {cfg.conformal.alpha}), per horizon step h:")
    signed_names = [g.name for g in policy.intervals.groups if g.kind == "signed"]
    norm_names = [g.name for g in policy.intervals.norm_groups]
    np.set_printoptions(precision=4, suppress=True)
    for h in range(q0["signed"].shape[0]):
        parts = [
            f"{n}: hi {q0['signed'][h, j, 0]:.4f} lo {q0['signed'][h, j, 1]:.4f}"
            for j, n in enumerate(signed_names)
        ]
        parts += [f"{n}: radius {q0['norm'][h, j]:.4f}" for j, n in enumerate(norm_names)]
        print(f"  h={h}: " + "; ".join(parts))


if __name__ == "__main__":
    main()
