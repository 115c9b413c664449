#!/usr/bin/env python
"""World speeds: env steps per second (expert actions), state only and with 96x96 images,
and seconds to record 100 expert demos.

    OMP_NUM_THREADS=1 MUJOCO_GL=egl python scripts/bench_worlds.py   # prints, writes docs/benchmarks.md
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import datasets
from benchdocs import write_section  # scripts/ is sys.path[0] when a script runs

from lerobot_conformal.demos import DemosConfig, record_demos
from lerobot_conformal.envs.worlds import get_world
from lerobot_conformal.recording import DatasetTarget

ROOT = Path(__file__).resolve().parent.parent


def steps_per_second(world_name: str, images: bool, steps: int) -> float:
    world = get_world(world_name)
    env = world.make_env(images)
    expert = world.make_expert()
    done, seed = 0, 0
    start = time.perf_counter()
    while done < steps:
        obs, _ = world.reset(env, seed)
        seed += 1
        for _ in range(world.max_steps):
            obs, _, terminated, truncated, _ = env.step(expert.act(world.expert_observation(env, obs)))
            done += 1
            if terminated or truncated or done >= steps:
                break
    elapsed = time.perf_counter() - start
    env.close()
    return done / elapsed


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--demos", type=int, default=100)
    parser.add_argument("--no-write-docs", action="store_true")
    args = parser.parse_args()
    datasets.disable_progress_bars()
    rows = []
    for world in ("conformal_reach", "panda_pick"):
        for images in (False, True):
            # gym_hil renders two cameras with software GL: far slower, fewer steps suffice
            n = args.steps if world == "conformal_reach" else max(args.steps // (20 if images else 5), 50)
            sps = steps_per_second(world, images, n)
            print(f"{world} images={images}: {sps:.0f} steps/s ({n} steps)")
            rows.append(
                f"| {world} | {'96x96 camera' if world == 'conformal_reach' and images else ('front + wrist cameras' if images else 'state only')} | {sps:.0f} |"
            )
    demo_rows = []
    for world, images in (("conformal_reach", False), ("conformal_reach", True), ("panda_pick", False)):
        with tempfile.TemporaryDirectory() as tmp:
            result = record_demos(
                DemosConfig(
                    world=world,
                    episodes=args.demos,
                    images=images,
                    dataset=DatasetTarget(repo_id="bench/demos", root=f"{tmp}/d"),
                ),
                progress=False,
            )
        print(f"{args.demos} demos {world} images={images}: {result['seconds']:.1f} s")
        demo_rows.append(f"| {world} | {'yes (video)' if images else 'no'} | {result['seconds']:.1f} |")
    body = "\n".join(
        [
            f"`OMP_NUM_THREADS=1 MUJOCO_GL=egl python scripts/bench_worlds.py --steps {args.steps} --demos {args.demos}`",
            "(scripted-expert actions, EGL software rendering, one thread).",
            "",
            "| world | observation | env steps per second |",
            "| --- | --- | --- |",
            *rows,
            "",
            f"| world | images | seconds to record {args.demos} demos |",
            "| --- | --- | --- |",
            *demo_rows,
        ]
    )
    print(body)
    if not args.no_write_docs:
        write_section("bench_worlds", "Worlds (`scripts/bench_worlds.py`)", body)


if __name__ == "__main__":
    main()
