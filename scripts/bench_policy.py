#!/usr/bin/env python
"""ConformalPolicy overhead: wrapped vs bare ACT per control step, side by side in one run.

    OMP_NUM_THREADS=1 python scripts/bench_policy.py            # prints, writes docs/benchmarks.md
    python scripts/bench_policy.py --episodes 3 --no-write-docs  # quicker, print only

Default ACT (dim_model 512, 4+1 layers, chunk 100), state only (14-D state and action, as a
bimanual arm, 10-D environment state), random weights: timing does not depend on training.
Each episode runs the bare policy and the wrapped one (select_action + observe every step)
on the same observations, alternating; the ratio is of medians over episodes.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch
from benchdocs import write_section  # scripts/ is sys.path[0] when a script runs
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.act.configuration_act import ACTConfig
from lerobot.policies.act.modeling_act import ACTPolicy

import lerobot_policy_conformal  # noqa: F401
from lerobot_conformal.policies.conformal import ConformalConfig, ConformalSettings
from lerobot_conformal.policies.conformal.modeling_conformal import ConformalPolicy

ROOT = Path(__file__).resolve().parent.parent
STATE, ENV, ACTION = 14, 10, 14


def make_base(n_action_steps: int) -> ACTPolicy:
    torch.manual_seed(0)
    config = ACTConfig(
        n_action_steps=n_action_steps,
        input_features={
            "observation.state": PolicyFeature(FeatureType.STATE, (STATE,)),
            "observation.environment_state": PolicyFeature(FeatureType.ENV, (ENV,)),
        },
        output_features={"action": PolicyFeature(FeatureType.ACTION, (ACTION,))},
        device="cpu",
        push_to_hub=False,
    )
    return ACTPolicy(config).eval()


def count_forwards(policy: torch.nn.Module) -> list[int]:
    counter = [0]
    model = policy.base.model if isinstance(policy, ConformalPolicy) else policy.model
    model.register_forward_hook(lambda *_: counter.__setitem__(0, counter[0] + 1))
    return counter


def run_episode(policy, observations, labels, mode: str) -> float:
    """mode: "bare"; "unlabelled" (select, u_t, observe(None)); "labelled" (a label every step)."""
    policy.reset()
    start = time.perf_counter()
    for obs, label in zip(observations, labels):
        policy.select_action(obs)
        if mode != "bare":
            _ = policy.last_uncertainty  # what the ask gate reads each step
            policy.observe(label if mode == "labelled" else None, 0.5)
    return (time.perf_counter() - start) / len(observations)


def bench(n_action_steps: int, episodes: int, steps: int) -> dict:
    base = make_base(n_action_steps)
    stats = {"action": {"mean": np.zeros(ACTION), "std": np.ones(ACTION)}}
    config = ConformalConfig.from_base(base.config, conformal=ConformalSettings())
    wrapped = ConformalPolicy.wrap(make_base(n_action_steps), config, dataset_stats=stats).eval()
    bare_forwards, wrapped_forwards = count_forwards(base), count_forwards(wrapped)
    rng = np.random.default_rng(0)
    times = {"bare": [], "unlabelled": [], "labelled": []}
    for episode in range(episodes + 1):  # the first round warms up (numba, allocator)
        observations = [
            {
                "observation.state": torch.tensor(rng.normal(size=(1, STATE)), dtype=torch.float32),
                "observation.environment_state": torch.tensor(rng.normal(size=(1, ENV)), dtype=torch.float32),
            }
            for _ in range(steps)
        ]
        labels = rng.normal(size=(steps, ACTION))
        modes = [("bare", base), ("unlabelled", wrapped), ("labelled", wrapped)]
        for mode, policy in modes if episode % 2 == 0 else modes[::-1]:
            t = run_episode(policy, observations, labels, mode)
            if episode:
                times[mode].append(t)
    # observe() alone, with the recorded chunks of a last episode in place
    wrapped.reset()
    observe_us = []
    for obs, label in zip(observations, labels):
        wrapped.select_action(obs)
        t0 = time.perf_counter()
        wrapped.observe(label, 0.5)
        observe_us.append((time.perf_counter() - t0) * 1e6)
    total_steps = 2 * (episodes + 1) * steps + steps
    median = {mode: float(np.median(t)) for mode, t in times.items()}
    return {
        "n_action_steps": n_action_steps,
        "bare_ms": 1e3 * median["bare"],
        "unlabelled_ms": 1e3 * median["unlabelled"],
        "labelled_ms": 1e3 * median["labelled"],
        "ratio_unlabelled": median["unlabelled"] / median["bare"],
        "ratio_labelled": median["labelled"] / median["bare"],
        "observe_us": float(np.median(observe_us)),
        "bare_forwards_per_step": bare_forwards[0] / ((episodes + 1) * steps),
        "wrapped_forwards_per_step": wrapped_forwards[0] / total_steps,
    }


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--no-write-docs", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(1)
    rows = []
    for n_action_steps in (100, 1):
        r = bench(n_action_steps, args.episodes, args.steps)
        print(
            f"ACT n_action_steps={n_action_steps}: bare {r['bare_ms']:.3f} ms/step; wrapped, unlabelled "
            f"{r['unlabelled_ms']:.3f} (x{r['ratio_unlabelled']:.3f}); wrapped, labelled {r['labelled_ms']:.3f} "
            f"(x{r['ratio_labelled']:.3f}); observe {r['observe_us']:.1f} us; forwards/step bare "
            f"{r['bare_forwards_per_step']:.3f} wrapped {r['wrapped_forwards_per_step']:.3f}"
        )
        rows.append(
            f"| {n_action_steps} | {r['bare_ms']:.3f} | {r['unlabelled_ms']:.3f} ({r['ratio_unlabelled']:.3f}) | "
            f"{r['labelled_ms']:.3f} ({r['ratio_labelled']:.3f}) | {r['observe_us']:.1f} | "
            f"{r['bare_forwards_per_step']:.3f} / {r['wrapped_forwards_per_step']:.3f} |"
        )
    body = "\n".join(
        [
            f"`OMP_NUM_THREADS=1 python scripts/bench_policy.py --episodes {args.episodes} --steps {args.steps}`: default ACT",
            "(dim_model 512, chunk 100), 14-D state and action, random weights, one CPU thread. Wrapped = select_action,",
            "reading u_t, and observe() every step, without a label (the usual step) or with one (every dim a signed",
            "pair: 2 x 14 trackers per horizon). Medians over episodes run in alternating order on the same observations.",
            "",
            "| n_action_steps | bare ms/step | wrapped, unlabelled (ratio) | wrapped, labelled (ratio) | observe(label) us | forward passes per step (bare / wrapped) |",
            "| --- | --- | --- | --- | --- | --- |",
            *rows,
            "",
            "With n_action_steps = 1 a new chunk comes every step and one label verifies all 100 horizons",
            "(2800 tracker updates); with 100 it verifies one horizon.",
        ]
    )
    print(body)
    if not args.no_write_docs:
        write_section("bench_policy", "ConformalPolicy overhead (`scripts/bench_policy.py`)", body)


if __name__ == "__main__":
    main()
