#!/usr/bin/env python
"""IQT benchmark: speed of one update + interval, and coverage/width against ACI and plain
quantile tracking on shifting streams with intermittent labels.

    OMP_NUM_THREADS=1 python scripts/bench_iqt.py            # prints tables, writes the docs
    python scripts/bench_iqt.py --calls 20000 --no-write-docs   # quicker, print only

Tables go to docs/benchmarks.md (between this script's markers), the figure to
docs/figures/iqt_tracking.png.
"""

from __future__ import annotations

import argparse
import platform
import time
from pathlib import Path

import numpy as np
from benchdocs import write_section  # scripts/ is sys.path[0] when a script runs

from lerobot_conformal.intervals import ChunkIntervals
from lerobot_conformal.iqt import IntermittentQuantileTracker
from lerobot_conformal.streams import compare_on_stream, label_probabilities, plot_tracking, score_stream

ROOT = Path(__file__).resolve().parent.parent


def time_update_and_interval(shape: tuple[int, ...], calls: int, p: float = 0.5) -> float:
    """Median over 5 blocks of microseconds per (update + interval) call."""
    rng = np.random.default_rng(0)
    tracker = IntermittentQuantileTracker(0.1, 0.05, shape)
    scores = rng.exponential(1.0, (256,) + shape)
    prediction = rng.normal(size=shape)
    for i in range(1000):  # warm up (numba compile, caches)
        tracker.update(scores[i % 256], p)
    blocks = []
    per_block = max(calls // 5, 1)
    for _ in range(5):
        start = time.perf_counter()
        for i in range(per_block):
            tracker.update(scores[i & 255], p)
            q = tracker.q
            _interval = (prediction - q, prediction + q)  # the interval read off the trackers
        blocks.append((time.perf_counter() - start) / per_block * 1e6)
    return float(np.median(blocks))


def time_chunk_observe(horizon: int, dim: int, calls: int) -> tuple[float, float]:
    """Microseconds per ChunkIntervals.record+observe (every horizon verified) and per interval."""
    rng = np.random.default_rng(0)
    ci = ChunkIntervals(dim, horizon)
    chunks = rng.normal(size=(64, horizon, dim))
    labels = rng.normal(size=(64, dim))
    for t in range(horizon + 200):
        ci.record(t, chunks[t % 64])
        ci.observe(t, labels[t % 64], 0.5)
    t0 = horizon + 200
    start = time.perf_counter()
    for i in range(calls):
        ci.record(t0 + i, chunks[i & 63])
        ci.observe(t0 + i, labels[i & 63], 0.5)
    observe_us = (time.perf_counter() - start) / calls * 1e6
    start = time.perf_counter()
    for i in range(calls):
        ci.interval(chunks[i & 63])
    interval_us = (time.perf_counter() - start) / calls * 1e6
    return observe_us, interval_us


def coverage_table(n: int, alpha: float, seed: int) -> tuple[list[str], dict]:
    rows = []
    figure_case = None
    for kind in ("step_change", "slow_drift", "heavy_tailed"):
        for rule, p in (("constant", 0.2), ("score_dependent", 0.2)):
            rng = np.random.default_rng(seed)
            scores = score_stream(kind, n, rng)
            probs = label_probabilities(rule, scores, p, rng)
            results = compare_on_stream(scores, probs, rng, alpha=alpha)
            cells = [f"{1 - r.miscoverage:.3f} / {r.mean_width:.2f}" for r in results.values()]
            rows.append(f"| {kind} | {rule} | {probs.mean():.2f} | " + " | ".join(cells) + " |")
            if kind == "step_change" and rule == "score_dependent":
                figure_case = (results, scores)
    return rows, figure_case


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--calls", type=int, default=100_000, help="timed calls per shape")
    parser.add_argument("--steps", type=int, default=20_000, help="stream length for the coverage table")
    parser.add_argument("--alpha", type=float, default=0.1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-write-docs", action="store_true", help="print only")
    args = parser.parse_args()

    lines = [
        f"Machine: {platform.processor() or platform.machine()}, Python {platform.python_version()}, "
        f"numpy {np.__version__}; `OMP_NUM_THREADS=1 python scripts/bench_iqt.py --calls {args.calls} --steps {args.steps}`.",
        "",
        f"### One IQT update + interval ({args.calls} calls per shape, median of 5 blocks; goal (100, 14) < 30 us)",
        "",
        "| trackers shape | us per update + interval |",
        "| --- | --- |",
    ]
    for shape in [(7,), (100, 7), (100, 14)]:
        us = time_update_and_interval(shape, args.calls)
        lines.append(f"| {shape} | {us:.1f} |")
        print(f"update+interval {shape}: {us:.1f} us")
    observe_us, interval_us = time_chunk_observe(100, 14, max(args.calls // 10, 1000))
    lines += [
        "",
        "ChunkIntervals for a 100 x 14 chunk, every dim a signed pair (2800 trackers): "
        f"record + observe with all 100 horizons verified {observe_us:.1f} us, interval {interval_us:.1f} us.",
        "",
        f"### Coverage / mean width at alpha = {args.alpha}, {args.steps} steps, labels by coin flips",
        "",
        "All-step coverage (every score is known to the benchmark; each method sees only the labelled",
        "ones) / mean threshold. QT = the same tracker without the 1/p weight; ACI = adaptive",
        "conformal inference on the labelled scores.",
        "",
        "| stream | label rule | mean p | IQT | QT | ACI |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    print(f"chunk observe 100x14: {observe_us:.1f} us, interval {interval_us:.1f} us")
    rows, (results, scores) = coverage_table(args.steps, args.alpha, args.seed)
    lines += rows
    print("\n".join(lines[-len(rows) - 2 :]))
    figure = ROOT / "docs" / "figures" / "iqt_tracking.png"
    if not args.no_write_docs:
        figure.parent.mkdir(parents=True, exist_ok=True)
        plot_tracking(results, scores, args.alpha, "step change, score-dependent labels (mean p 0.2)", figure)
        lines += ["", "![q_t and trailing coverage](figures/iqt_tracking.png)"]
        write_section("bench_iqt", "IQT core (`scripts/bench_iqt.py`)", "\n".join(lines))


if __name__ == "__main__":
    main()
