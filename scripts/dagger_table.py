#!/usr/bin/env python
"""Per-round table of one or more lerobot-conformal-dagger runs, from their metrics.json:
robot query rate, labels, all-step coverage per score group, success with help, and the
gate-off autonomous success / current-strategy rate of the policy deployed in the round
(the last row: after the final fine-tune). The tables in docs/dagger.md come from it:

    python scripts/dagger_table.py outputs/demo [outputs/other_run ...]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def table(run: Path) -> str:
    m = json.loads((run / "metrics.json").read_text())
    groups = list(m.get("group_coverage", {}))
    shift = m.get("shift_round")
    lines = [
        f"{run}: world {m['world']}, gate {m['gate']}, p_h {m['p_h']}, tau {m['tau']:.3f}, first shifted round {shift}",
        "",
        "| round | robot query rate | labels | " + " | ".join(f"coverage {g}" for g in groups)
        + " | success (with help) | autonomous success | follows current strategy |",
        "|" + " --- |" * (6 + len(groups)),
    ]  # fmt: skip
    for r in m["rounds"]:
        a = r.get("autonomous") or {}
        cov = (
            [f"{r['group_coverage'][g]['all_steps']:.3f}" for g in groups]
            if r.get("group_coverage")
            else ["-"] * len(groups)
        )
        mark = " (shift)" if r["round"] == shift else ""
        lines.append(
            f"| {r['round']}{mark} | {r['query_rate_robot']:.2f} | {r['labels']} | " + " | ".join(cov)
            + f" | {r['success_rate']:.2f} | {a.get('success_rate', float('nan')):.2f} | {a.get('current_strategy_rate', float('nan')):.2f} |"
        )  # fmt: skip
    final = m.get("final_autonomous") or {}
    if final:
        cells = (
            ["final", "", ""]
            + [""] * len(groups)
            + ["", f"{final['success_rate']:.2f}", f"{final['current_strategy_rate']:.2f}"]
        )
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", goals(m)]
    total = sum(r["labels"] for r in m["rounds"])
    over = ", ".join(f"{g} {c['all_steps']:.3f}" for g, c in m.get("group_coverage", {}).items())
    lines += ["", f"labels in all: {total}; all-step coverage over the run: {over}"]
    return "\n".join(lines)


def goals(m: dict) -> str:
    """The method's goals on a run with a shift: quiet before (last pre-shift round's robot
    query rate <= 0.10), loud at it (first shifted round >= max(3 x that, 0.25)), quiet
    after (last round <= 0.15), autonomous again (final success and current-strategy rate
    >= 0.8), calibrated (all-step coverage per score group within 0.05 of 1 - alpha)."""
    rounds, k = m["rounds"], m.get("shift_round")
    if not k or k >= len(rounds):
        return "goals: not applicable (no shift inside the run)"
    pre, first, last = (
        rounds[k - 1]["query_rate_robot"],
        rounds[k]["query_rate_robot"],
        rounds[-1]["query_rate_robot"],
    )
    final = m.get("final_autonomous") or {}
    target = 1 - m["alpha"]
    checks = {
        f"pre-shift {pre:.2f} <= 0.10": pre <= 0.10,
        f"first shifted {first:.2f} >= {max(3 * pre, 0.25):.2f}": first >= max(3 * pre, 0.25),
        f"last {last:.2f} <= 0.15": last <= 0.15,
        f"final autonomous success {final.get('success_rate', 0):.2f} >= 0.8": final.get("success_rate", 0)
        >= 0.8,
        f"final current strategy {final.get('current_strategy_rate', 0):.2f} >= 0.8": final.get(
            "current_strategy_rate", 0
        )
        >= 0.8,
    }
    for g, c in m.get("group_coverage", {}).items():
        checks[f"coverage {g} {c['all_steps']:.3f} within 0.05 of {target:.2f}"] = (
            abs(c["all_steps"] - target) <= 0.05
        )
    failed = [name for name, ok in checks.items() if not ok]
    return "goals: all hold" if not failed else "goals not met: " + "; ".join(failed)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "runs", nargs="+", type=Path, help="output directories of lerobot-conformal-dagger runs"
    )
    args = parser.parse_args()
    for run in args.runs:
        if not (run / "metrics.json").exists():
            parser.error(f"{run / 'metrics.json'} does not exist")
        print(table(run))
        print()


if __name__ == "__main__":
    main()
