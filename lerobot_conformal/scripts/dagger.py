"""lerobot-conformal-dagger: deploy, ask when unsure, record the corrections, fine-tune, repeat.

With no arguments it runs the embedded default: conformal_reach, 200 DART-noised demos of the
expert's first strategy ("left"), a small ACT trained on them and wrapped with IQT intervals
(split-conformal warm start on 10 held-out demos), then 6 rounds of 20 episodes with the
expert switching to "right" from round 2, fine-tuning between rounds.

    lerobot-conformal-dagger                                  # the default
    lerobot-conformal-dagger --config_path=configs/reach_diffusion.yaml
    lerobot-conformal-dagger --gate.type=thrifty              # a baseline gate, same everything else
    lerobot-conformal-dagger --policy.path=<checkpoint> --gate.type=human --gate.p_h=0.1
    lerobot-conformal-dagger --output_dir=outputs/dagger --resume=true   # after a Ctrl-C
"""

import logging
import sys

import draccus

from lerobot_conformal.dagger.config import DaggerConfig, retarget_gate
from lerobot_conformal.scripts._cli import run_readably


def main() -> None:
    # A config file written for one gate still runs with --gate.type=<another>.
    sys.argv[1:] = retarget_gate(sys.argv[1:])
    run_readably(run)


@draccus.wrap()
def run(cfg: DaggerConfig) -> None:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    import datasets

    datasets.disable_progress_bars()  # one "Map" bar per saved episode would drown ours
    from lerobot_conformal.dagger.loop import run_dagger

    try:
        report = run_dagger(cfg)
    except KeyboardInterrupt:
        print(f"\ninterrupted. Everything up to the last finished episode is in {cfg.output_dir}; "
              f"continue with --output_dir={cfg.output_dir} --resume=true", file=sys.stderr)  # fmt: skip
        sys.exit(130)
    out = cfg.output_dir
    print("\nround  success  action_error  coverage  width    robot_q  human_q")
    for m in report["rounds"]:
        print(
            f"{m['round']:>5}  {m['success_rate']:7.2f}  {m['action_error']:12.4f}  {m['coverage']:8.3f}  "
            f"{m['mean_width']:.4f}  {m['queries_robot']:7d}  {m['queries_human']:7d}"
        )
    print(
        f"\noutputs in {out}/: metrics.json, report.md, report.png, dataset/ (LeRobotDataset), checkpoints/"
    )
    if cfg.viz == "save":
        print(f"rerun recording: {out}/run.rrd (open with `rerun {out}/run.rrd`)")


if __name__ == "__main__":
    main()
