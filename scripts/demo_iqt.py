#!/usr/bin/env python
"""IQT demonstration: a score stream whose scale jumps 4x halfway (an expert shift), labels
that arrive mostly when the score is large (a robot asking when unsure), and three online
quantile methods side by side. Writes a figure and a summary to --output_dir.

    python scripts/demo_iqt.py --output_dir outputs/demo
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from lerobot_conformal.streams import compare_on_stream, label_probabilities, plot_tracking, score_stream


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--output_dir", type=Path, default=Path("outputs/demo"))
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--alpha", type=float, default=0.1)
    parser.add_argument("--mean_p", type=float, default=0.2, help="mean label probability")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    if not 0 < args.alpha < 1 or not 0.05 <= args.mean_p <= 0.8:
        parser.error("need 0 < alpha < 1 and 0.05 <= mean_p <= 0.8")

    rng = np.random.default_rng(args.seed)
    scores = score_stream("step_change", args.steps, rng)
    p = label_probabilities("score_dependent", scores, args.mean_p, rng)
    results = compare_on_stream(scores, p, rng, alpha=args.alpha)
    args.output_dir.mkdir(parents=True, exist_ok=True)
    figure = args.output_dir / "iqt_demo.png"
    plot_tracking(results, scores, args.alpha, "step change at half time, score-dependent labels", figure)
    summary = {
        name: {"coverage_all_steps": 1 - r.miscoverage, "mean_threshold": r.mean_width}
        for name, r in results.items()
    }
    summary["target_coverage"] = 1 - args.alpha
    summary["labels"] = int(round(p.sum()))
    (args.output_dir / "iqt_demo.json").write_text(json.dumps(summary, indent=2))
    print(f"target coverage {1 - args.alpha:.2f}, labels on ~{p.mean():.0%} of {args.steps} steps")
    for name, r in results.items():
        print(f"  {name:4s} all-step coverage {1 - r.miscoverage:.3f}  mean threshold {r.mean_width:.2f}")
    print(f"figure: {figure}\nsummary: {args.output_dir / 'iqt_demo.json'}")


if __name__ == "__main__":
    main()
