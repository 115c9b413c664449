#!/usr/bin/env python
"""rerun logging cost: the deployment loop on conformal_reach with 96x96 images, with and
without saving the tube to an .rrd, side by side in one run (alternating episodes).

    OMP_NUM_THREADS=1 MUJOCO_GL=egl python scripts/bench_viz.py   # prints, writes docs/benchmarks.md
Goal: logging on slows the loop by at most 20%.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import datasets
import numpy as np
import torch
from benchdocs import write_section  # scripts/ is sys.path[0] when a script runs

ROOT = Path(__file__).resolve().parent.parent


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--no-write-docs", action="store_true")
    args = parser.parse_args()
    datasets.disable_progress_bars()
    torch.set_num_threads(1)
    from lerobot_conformal.dagger.bootstrap import fresh_base_config, load_policy
    from lerobot_conformal.dagger.config import DaggerConfig, PolicySource
    from lerobot_conformal.dagger.episode import EpisodeContext, run_episode
    from lerobot_conformal.dagger.gates import ConformalGateConfig, GateSetup, make_gate
    from lerobot_conformal.demos import DemosConfig, record_demos
    from lerobot_conformal.envs.worlds import get_world
    from lerobot_conformal.policies.conformal.wrapping import PolicyPath, WrapConfig, wrap_checkpoint
    from lerobot_conformal.recording import DatasetTarget
    from lerobot_conformal.training import train_policy
    from lerobot_conformal.viz import TubeLogger

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        record_demos(
            DemosConfig(episodes=5, dataset=DatasetTarget(repo_id="bench/viz", root=str(tmp / "demos"))),
            progress=False,
        )
        source = PolicySource(train_steps=30, chunk_size=10, n_action_steps=1)
        checkpoint = train_policy(dataset_repo_id="bench/viz", dataset_root=tmp / "demos", output_dir=tmp / "train",
                                  steps=30, policy=fresh_base_config(source), batch_size=8, num_workers=0)  # fmt: skip
        cfg = DaggerConfig(
            images=True, output_dir=tmp / "run", gate=ConformalGateConfig(tau_scale=None)
        )  # no warm start here
        wrap_checkpoint(
            WrapConfig(
                policy=PolicyPath(str(checkpoint)), output_dir=tmp / "conformal", conformal=cfg.conformal
            )
        )
        policy, pre, post = load_policy(tmp / "conformal")
        world = get_world("conformal_reach")
        env = world.make_env(images=True)
        expert = world.make_expert("left")
        gate = make_gate(cfg.gate)
        gate.prepare(
            GateSetup(
                policy=policy,
                preprocessor=pre,
                directory=tmp / "gate",
                seed=0,
                batch_size=8,
                finetune_steps=0,
            )
        )
        logger = TubeLogger.from_config(
            DaggerConfig(images=True, viz="save", output_dir=tmp), policy, tmp, world, gate.threshold
        )
        times = {"off": [], "on": []}
        steps = {"off": 0, "on": 0}
        for episode in range(2 * args.episodes + 2):
            mode = "on" if episode % 2 else "off"
            start = time.perf_counter()
            run = EpisodeContext(
                policy, pre, post, world, env, expert, gate, cfg, logger if mode == "on" else None
            )
            result = run_episode(run, episode // 2, 0)
            if episode >= 2:  # the first pair warms up
                times[mode].append((time.perf_counter() - start) / result.steps)
                steps[mode] += result.steps
        logger.close()
        env.close()
        size_mb = (tmp / "run.rrd").stat().st_size / 1e6
    off, on = float(np.median(times["off"])), float(np.median(times["on"]))
    print(
        f"loop ms/step: logging off {off * 1e3:.2f}, on {on * 1e3:.2f}, ratio {on / off:.3f}; rrd {size_mb:.1f} MB"
    )
    body = "\n".join(
        [
            f"`OMP_NUM_THREADS=1 MUJOCO_GL=egl python scripts/bench_viz.py --episodes {args.episodes}`: the deployment loop",
            "(tiny ACT, conformal gate, 96x96 camera images rendered and recorded) on conformal_reach, episodes",
            "alternating with and without `TubeLogger` saving to an .rrd; medians of ms per control step.",
            "",
            "| logging | ms per step | ratio |",
            "| --- | --- | --- |",
            f"| off | {off * 1e3:.2f} | 1.000 |",
            f"| on (save .rrd, images included) | {on * 1e3:.2f} | {on / off:.3f} |",
            "",
            f"Goal: ratio <= 1.20. Recording size: {size_mb:.1f} MB for {steps['on']} steps.",
        ]
    )
    print(body)
    if not args.no_write_docs:
        write_section("bench_viz", "rerun logging (`scripts/bench_viz.py`)", body)


if __name__ == "__main__":
    main()
