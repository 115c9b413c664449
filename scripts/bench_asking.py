#!/usr/bin/env python
"""The asking dynamics of the conformal gate on synthetic closed-loop streams.

A robot asks (p_r = 1) while its IQT quantile q_t exceeds tau; a human steps in with p_h; the
label probability is p_t = 1 - (1 - p_r)(1 - p_h), and IQT updates with the 1/p_t weight.
Scores are exponential with a scale that follows the embedded default's six rounds of ~600
steps: in distribution (rounds 0-1, scale 1), the first round after an expert shift (scale
4), then rounds in which fine-tuning catches up (scales 1.5, 1.2, 1.1). tau = tau_scale x
the warm start q0 (the in-distribution quantile). Prints, per setting and round, the robot
query rate, then the all-step miscoverage over the run and the false alarms (asking bouts in
the in-distribution rounds): how many per run, their mean and longest length. Not modelled:
the re-warm-start after fine-tuning (docs/method.md), which the loop adds on top.

    python scripts/bench_asking.py                   # the table in docs/method.md (tau = 3 q0)
    python scripts/bench_asking.py --tau_scale 2     # the same at the earlier default

What it shows: how many steps one rare label makes the robot ask, as lr, p_h and the step
scale change, with the shift reaction and coverage beside it.
"""

from __future__ import annotations

import argparse

import numpy as np

from lerobot_conformal.iqt import IntermittentQuantileTracker

ROUND_STEPS = 600  # 20 episodes of ~30 steps
ROUND_SCALES = (1.0, 1.0, 4.0, 1.5, 1.2, 1.1)


def simulate(lr: float, p_h: float, window: int | None, tau_scale: float, alpha: float, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    q_ref = -np.log(alpha)  # the (1 - alpha) quantile of Exp(1): the warm start
    tau = tau_scale * q_ref
    # window None: a fixed step, lr in units of the warm start (so the same lr compares)
    tracker = IntermittentQuantileTracker(alpha, lr if window else lr * q_ref, window=window, q0=q_ref)
    scales = np.repeat(ROUND_SCALES, ROUND_STEPS)
    scores = rng.exponential(scales)
    asking = np.zeros(len(scores), dtype=bool)
    miss = np.zeros(len(scores), dtype=bool)
    for t, s in enumerate(scores):
        q = float(tracker.q)
        asking[t] = q > tau
        miss[t] = s > q
        p_t = 1.0 if asking[t] else p_h  # 1 - (1 - p_r)(1 - p_h) with p_r in {0, 1}
        labelled = asking[t] or rng.random() < p_h
        tracker.update(s, p_t, observed=labelled)
    calm = asking[: 2 * ROUND_STEPS]  # the in-distribution rounds: every bout there is a false alarm
    edges = np.diff(np.r_[0, calm.astype(np.int8), 0])
    bouts = np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)
    return {
        "query_rate": asking.reshape(len(ROUND_SCALES), ROUND_STEPS).mean(axis=1),
        "miscoverage": miss.mean(),
        "bouts": bouts,
    }


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--seeds", type=int, default=30)
    parser.add_argument("--alpha", type=float, default=0.1)
    parser.add_argument("--tau_scale", type=float, default=3.0, help="tau / q0 (the deployment default is 3)")
    args = parser.parse_args()
    settings = [
        (lr, p_h, window) for window in (100, None) for lr in (0.15, 0.05, 0.02) for p_h in (0.1, 0.2)
    ]
    print(f"tau = {args.tau_scale} x q0, alpha = {args.alpha}, {args.seeds} seeds; hard rule, one tracker")
    print("| step scale | lr | p_h | robot query rate per round (score scale " + ", ".join(map(str, ROUND_SCALES))
          + ") | miscoverage | false alarms in rounds 0-1: count per run, mean / longest bout (steps) |")  # fmt: skip
    print("| --- | --- | --- | --- | --- | --- |")
    for lr, p_h, window in settings:
        runs = [simulate(lr, p_h, window, args.tau_scale, args.alpha, seed) for seed in range(args.seeds)]
        rates = np.mean([r["query_rate"] for r in runs], axis=0)
        scale = f"window max (k={window})" if window else "fixed (lr x q0)"
        bouts = np.concatenate([r["bouts"] for r in runs])
        alarms = f"{len(bouts) / len(runs):.1f}, {bouts.mean():.0f} / {bouts.max()}" if len(bouts) else "0"
        print(f"| {scale} | {lr} | {p_h} | " + " ".join(f"{x:.2f}" for x in rates)
              + f" | {np.mean([r['miscoverage'] for r in runs]):.3f} | {alarms} |")  # fmt: skip


if __name__ == "__main__":
    main()
