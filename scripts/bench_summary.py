"""Summaries and plots of the gate benchmark, computed from its raw records only.

    python scripts/bench_summary.py docs/benchmarks/dagger_records.jsonl            # print
    python scripts/bench_summary.py docs/benchmarks/dagger_records.jsonl --write-docs

Per context (world, policy, shift, p_h; every gate's own thresholds): labels per round and
the autonomous action error to the current expert per round, one line per gate, with 95%
bootstrap bands over seeds (docs/figures/bench_<context>.png); "labels to recover" after a
shift; robot queries in the first shifted round; labels against post-shift error over the
budget sweep; the issue's goals, checked.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from benchdocs import write_section  # noqa: E402

FIGURES = Path(__file__).resolve().parent.parent / "docs" / "figures"
RECOVERY_FACTOR = 1.5


def load(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def bootstrap_band(values: np.ndarray, n: int = 2000, seed: int = 0) -> tuple[float, float]:
    """95% percentile bootstrap interval of the mean over seeds (NaN with < 2 seeds)."""
    values = np.asarray(values, dtype=float)
    if len(values) < 2:
        return float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    means = rng.choice(values, size=(n, len(values)), replace=True).mean(axis=1)
    return float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


def runs_of(records: list[dict]) -> dict[tuple, list[dict]]:
    """(world, policy, shift, p_h, gate, budget_mode, seed) -> its records by round."""
    runs = defaultdict(list)
    for r in records:
        runs[(r["world"], r["policy"], r["shift"], r["p_h"], r["gate"], r["budget_mode"], r["seed"])].append(
            r
        )
    return {k: sorted(v, key=lambda r: r["round"]) for k, v in runs.items()}


def shift_round(run: list[dict]) -> int | None:
    shifted = [r["round"] for r in run if r["shifted"]]
    return min(shifted) if shifted else None


def labels_to_recover(run: list[dict]) -> tuple[int, bool] | None:
    """Expert labels from the first shifted round until the deployed policy's autonomous error
    to the current expert is within RECOVERY_FACTOR x its pre-shift level: (labels, recovered)."""
    s = shift_round(run)
    if s is None or s == 0:
        return None
    pre = run[s - 1]["autonomous_action_error"]
    if pre is None:
        return None
    labels = 0
    for r in run[s:]:
        if (
            r["round"] > s
            and r["autonomous_action_error"] is not None
            and r["autonomous_action_error"] <= RECOVERY_FACTOR * pre
        ):
            return labels, True
        labels += r["labels"]
    return labels, False


def contexts(runs: dict) -> dict[tuple, dict[str, list[list[dict]]]]:
    """Context (world, policy, shift, p_h) -> gate -> its runs (own thresholds only)."""
    out: dict = defaultdict(lambda: defaultdict(list))
    for (world, policy, shift, p_h, gate, budget, _), run in runs.items():
        if budget == "own":
            out[(world, policy, shift, 0.2 if gate == "never" else p_h)][gate].append(run)
    return out


def plot_context(context: tuple, by_gate: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_l, ax_e) = plt.subplots(1, 2, figsize=(11, 4))
    for gate, runs in sorted(by_gate.items()):
        rounds = min(len(r) for r in runs)
        x = np.arange(rounds)
        for ax, key in ((ax_l, "labels"), (ax_e, "autonomous_action_error")):
            values = np.array(
                [[r[i][key] if r[i][key] is not None else np.nan for i in range(rounds)] for r in runs],
                dtype=float,
            )
            if key == "labels":
                values, xs = values[:, :-1], x[:-1]  # the final policy has no deployment round
            else:
                xs = x
            mean = np.nanmean(values, axis=0)
            line = ax.plot(xs, mean, marker="o", label=f"{gate} ({len(runs)} seeds)")[0]
            bands = np.array(
                [bootstrap_band(values[:, i][~np.isnan(values[:, i])]) for i in range(values.shape[1])]
            )
            ax.fill_between(xs, bands[:, 0], bands[:, 1], color=line.get_color(), alpha=0.15)
    s = shift_round(next(iter(by_gate.values()))[0])
    for ax in (ax_l, ax_e):
        if s is not None:
            ax.axvline(s - 0.5, color="tab:orange", lw=2)
        ax.set_xlabel("round (the policy deployed in it; last: after the final fine-tune)")
    ax_l.set_ylabel("expert labels in the round")
    ax_e.set_ylabel("autonomous action error to the current expert")
    ax_e.legend(fontsize=7)
    fig.suptitle(" / ".join(str(c) for c in context) + " (95% bootstrap bands over seeds; orange: the shift)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def mean_ci(values: list[float]) -> str:
    if not values:
        return "-"
    lo, hi = bootstrap_band(np.array(values))
    band = "" if np.isnan(lo) else f" [{lo:.0f}, {hi:.0f}]"
    return f"{np.mean(values):.0f}{band}"


def summarize(records: list[dict], figures: Path | None) -> tuple[str, list[str]]:
    runs = runs_of(records)
    lines, goals = [], []
    for context, by_gate in sorted(contexts(runs).items()):
        name = "_".join(str(c) for c in context).replace(".", "")
        if figures is not None:
            plot_context(context, by_gate, figures / f"bench_{name}.png")
            lines += [
                f"### {' / '.join(str(c) for c in context)}",
                "",
                f"![{name}](figures/bench_{name}.png)",
                "",
            ]
        else:
            lines += [f"### {' / '.join(str(c) for c in context)}", ""]
        lines += ["| gate | seeds | labels (all rounds) | robot queries, first shifted round | labels to recover (recovered/seeds) | final autonomous success | final error to current expert | forward passes / step | ms / step |",
                  "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]  # fmt: skip
        table = {}
        for gate, gate_runs in sorted(by_gate.items()):
            s = shift_round(gate_runs[0])
            total = [sum(r["labels"] for r in run) for run in gate_runs]
            first = [run[s]["robot_queries"] for run in gate_runs] if s is not None else []
            recover = [labels_to_recover(run) for run in gate_runs]
            recover = [x for x in recover if x is not None]
            final = [run[-1] for run in gate_runs]
            success = [f["autonomous_success"] for f in final if f["autonomous_success"] is not None]
            error = [f["autonomous_action_error"] for f in final if f["autonomous_action_error"] is not None]
            table[gate] = {"total": total, "first": first, "recover": recover, "error": error}
            recovered = sum(ok for _, ok in recover)
            deployed = [
                r
                for run in gate_runs
                for r in run
                if not r["final"] and r["forward_passes_per_step"] is not None
            ]
            cost = (f" {np.mean([r['forward_passes_per_step'] for r in deployed]):.2f} | {np.mean([r['ms_per_step'] for r in deployed]):.2f} |"
                    if deployed else " - | - |")  # fmt: skip
            lines.append(
                f"| {gate} | {len(gate_runs)} | {mean_ci(total)} | {mean_ci(first)} | "
                f"{mean_ci([n for n, _ in recover]) if recover else '-'} ({recovered}/{len(recover)}) | "
                f"{np.mean(success):.2f} | {np.mean(error):.3f} |" + cost if success else f"| {gate} | {len(gate_runs)} | {mean_ci(total)} | - | - | - | - |" + cost
            )  # fmt: skip
        lines.append("")
        goals += check_goals(context, table)
    return "\n".join(lines), goals


BASELINES = ("human", "random", "safe", "lazy", "ensemble", "thrifty")


def check_goals(context: tuple, table: dict) -> list[str]:
    world, policy, shift, p_h = context
    if (world, policy, p_h) != ("conformal_reach", "act", 0.2) or "conformal" not in table:
        return []
    out = []
    conformal = table["conformal"]
    present = [g for g in BASELINES if g in table]
    if shift == "sudden":
        # labels to recover, the median over seeds; a seed that never recovered counts as infinite
        def recover(gate):
            values = [n if ok else np.inf for n, ok in table[gate]["recover"]]
            return float(np.median(values)) if values else float("nan")

        learners = [g for g in present if table[g]["recover"]]
        if learners and conformal["recover"] and np.isinf(recover("conformal")):
            out.append("sudden shift: in the median seed conformal did not recover within the run (error back within "
                       f"{RECOVERY_FACTOR}x its pre-shift level): goal not met")  # fmt: skip
        elif learners and conformal["recover"] and np.isinf(min(recover(g) for g in learners)):
            out.append(f"sudden shift: conformal needs {recover('conformal'):.0f} labels to recover (median); no baseline "
                       f"recovered within the run in most seeds ({', '.join(learners)}): the ratio is not defined; "
                       "holds only in that weak sense")  # fmt: skip
        elif learners and conformal["recover"]:
            best = min(learners, key=recover)
            ratio = recover("conformal") / recover(best) if recover(best) > 0 else float("inf")
            out.append(f"sudden shift: conformal needs {recover('conformal'):.0f} labels to recover (median), the best baseline "
                       f"({best}) {recover(best):.0f}: ratio {ratio:.2f} (goal <= 0.7): {'holds' if ratio <= 0.7 else 'fails'}")  # fmt: skip
        for other in ("ensemble", "safe"):
            if other in table and table[other]["first"]:
                a, b = np.mean(conformal["first"]), np.mean(table[other]["first"])
                out.append(f"first shifted round robot queries: conformal {a:.0f} vs {other} {b:.0f}: "
                           f"{'holds' if a > b else 'fails'} (goal: more)")  # fmt: skip
    if shift == "none" and present:
        best = min(present, key=lambda g: np.mean(table[g]["error"]) if table[g]["error"] else np.inf)
        a, b = np.mean(conformal["total"]), np.mean(table[best]["total"])
        out.append(f"no shift: conformal spends {a:.0f} labels, the best baseline by final error ({best}) {b:.0f}: "
                   f"{'holds' if a <= b else 'fails'} (goal: no more)")  # fmt: skip
    return out


def budget_sweep(records: list[dict], figure: Path | None) -> str:
    runs = runs_of(records)
    points = defaultdict(list)  # gate -> (labels, final error)
    for (world, policy, shift, p_h, gate, budget, _), run in runs.items():
        if (world, policy, shift, p_h) == ("conformal_reach", "act", "sudden", 0.2) and (
            budget == "own" or budget.startswith("target_rate")
        ):
            final = run[-1]["autonomous_action_error"]
            if final is not None:
                points[gate].append((sum(r["labels"] for r in run), final, budget))
    if not points:
        return ""
    if figure is not None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6, 4))
        for gate, pts in sorted(points.items()):
            pts = np.array([(a, b) for a, b, _ in pts])
            ax.plot(pts[:, 0], pts[:, 1], "o", label=gate, alpha=0.7)
        ax.set_xlabel("expert labels over the run")
        ax.set_ylabel("final autonomous error to the new expert")
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(figure, dpi=110)
        plt.close(fig)
    return f"![budget sweep](figures/{figure.name})\n" if figure is not None else ""


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("records", type=Path)
    parser.add_argument(
        "--write-docs",
        action="store_true",
        help="write the plots and the bench_dagger section of docs/benchmarks.md",
    )
    args = parser.parse_args()
    records = load(args.records)
    figures = FIGURES if args.write_docs else None
    body, goals = summarize(records, figures)
    sweep = budget_sweep(records, FIGURES / "bench_budget_sweep.png" if args.write_docs else None)
    runs = len(runs_of(records))
    goals_text = (
        "\n".join(f"- {g}" for g in goals) or "- (no context with both conformal and the baselines yet)"
    )
    text = (f"{runs} finished runs in `{args.records}`.\n\n{body}\n**Budget sweep** (labels against final error, sudden "
            f"shift, p_h 0.2; own thresholds and target rates):\n\n{sweep}\n**Goals**:\n\n{goals_text}\n")  # fmt: skip
    print(text)
    if args.write_docs:
        write_section("bench_dagger", "Gates against each other (lerobot-conformal-bench)", text)


if __name__ == "__main__":
    main()
