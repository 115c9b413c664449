"""The run's report: metrics.json (per round), report.png and report.md, from episodes.jsonl."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from lerobot_conformal.recording import QuerySource


def round_metrics(episodes: list[dict], rounds: int) -> list[dict[str, Any]]:
    """One object per round with at least the fields the issue names; step-weighted means."""
    metrics = []
    for r in range(rounds):
        eps = [e for e in episodes if e["round"] == r]
        if not eps:
            continue
        steps = np.array([e["steps"] for e in eps], dtype=float)

        def weighted(key: str, eps=eps, steps=steps) -> float:
            return float(np.sum([e[key] * e["steps"] for e in eps]) / steps.sum())

        metrics.append(
            {
                "round": r,
                "episodes": len(eps),
                "steps": int(steps.sum()),
                "success_rate": float(np.mean([e["success"] for e in eps])),
                "action_error": weighted("action_error"),
                "coverage": weighted("coverage"),
                "mean_width": weighted("mean_width"),
                "queries_robot": int(sum(e["queries_robot"] for e in eps)),
                "queries_human": int(sum(e["queries_human"] for e in eps)),
                "labels": int(sum(e["labels"] for e in eps)),
                "query_rate_robot": float(sum(e["queries_robot"] for e in eps) / steps.sum()),
                "strategies": sorted({e["strategy"] for e in eps}),
                "group_coverage": group_coverage(eps),
                # Measured cost of deciding: forward passes of the policy and of the gate's own
                # policies (ensemble members), and time in policy, intervals and gate, per step.
                "forward_passes_per_step": _per_step(eps, "forward_passes"),
                "ms_per_step": None
                if _per_step(eps, "decision_seconds") is None
                else 1000 * _per_step(eps, "decision_seconds"),
            }
        )
    return metrics


def _per_step(episodes: list[dict], key: str) -> float | None:
    if not all(key in e for e in episodes):
        return None  # episodes recorded before the figure existed
    return float(sum(e[key] for e in episodes) / sum(e["steps"] for e in episodes))


def group_coverage(episodes: list[dict]) -> dict[str, dict[str, float | None]]:
    """Per score group over the episodes: `all_steps` (the truth, simulation only),
    `labelled` (among labelled steps) and `weighted` (1 - sum(miss / p_t) / steps over the
    labelled steps: an unbiased estimate of all_steps from what a real robot sees)."""
    eps = [e for e in episodes if "group_coverage" in e]
    if not eps:
        return {}
    steps = sum(e["steps"] for e in eps)
    labels = sum(e["labels"] for e in eps)
    out = {}
    for name in eps[0]["group_coverage"]:
        total = {
            k: sum(e["group_coverage"][name][k] for e in eps)
            for k in ("hits", "labelled_hits", "weighted_misses")
        }
        out[name] = {
            "all_steps": total["hits"] / steps,
            "labelled": total["labelled_hits"] / labels if labels else None,
            "weighted": 1.0 - total["weighted_misses"] / steps,
        }
    return out


def shift_round(cfg) -> int | None:
    if cfg.shift.kind == "none":
        return None
    return int(cfg.shift.at_episode // cfg.episodes_per_round)


def _threshold_text(report: dict, cfg) -> str:
    if report["tau"] is not None:
        return f"tau = {report['tau']:.4f} ({cfg.gate.rule})"
    return "threshold = " + ("-" if report["threshold"] is None else f"{report['threshold']:.4g}")


def gate_threshold(run) -> float | None:
    if not run.state_path.exists():
        return None
    saved = json.loads(run.state_path.read_text()).get("gate_state")
    path = Path(saved) / "gate_state.json" if saved else None
    return json.loads(path.read_text()).get("threshold") if path is not None and path.exists() else None


def write_report(run, cfg, interrupted: bool = False) -> dict:
    episodes = run.episode_summaries()
    rounds = round_metrics(episodes, cfg.rounds)
    state = run.load_state() if run.state_path.exists() else {}
    autonomy = state.get("autonomous", {})
    for m in rounds:
        if str(m["round"]) in autonomy:
            m["autonomous"] = autonomy[str(m["round"])]
        # after this round's fine-tune: trackers re-warm-started (True), kept for lack of
        # held-out pairs (False), nothing held out (None)
        m["recalibrated"] = state.get("recalibrated", {}).get(str(m["round"]))
    report = {
        "world": cfg.world,
        "gate": cfg.gate.type,
        "tau": gate_threshold(run) if cfg.gate.type == "conformal" else None,
        "shift": {
            "kind": cfg.shift.kind,
            "before": cfg.shift.before,
            "after": cfg.shift.after,
            "at_episode": cfg.shift.at_episode,
        },
        "shift_round": shift_round(cfg),
        # The gate's threshold as used (conformal: tau on u_t), from its saved state.
        "threshold": gate_threshold(run),
        "alpha": cfg.conformal.alpha,
        "p_h": cfg.gate.p_h,
        # every episode, every round's fine-tune and the final evaluation done
        "complete": not interrupted
        and len(episodes) == cfg.total_episodes
        and len(state.get("finetuned_rounds", [])) == cfg.rounds
        and (cfg.eval_episodes == 0 or str(cfg.rounds) in autonomy),
        "rounds": rounds,
        "final_autonomous": autonomy.get(str(cfg.rounds)),
        "group_coverage": group_coverage(episodes),  # over the whole run
    }
    out = run.out
    (out / "metrics.json").write_text(json.dumps(report, indent=2))
    figure = out / "report.png"
    if episodes:
        plot_report(episodes, rounds, report, figure)
    lines = [
        f"# ConformalDAgger run: {cfg.world}, gate `{cfg.gate.type}`",
        "",
        f"Expert shift: {cfg.shift.kind} ({cfg.shift.before} -> {cfg.shift.after} at episode {cfg.shift.at_episode};"
        f" first shifted round {report['shift_round']}). alpha = {cfg.conformal.alpha}, {_threshold_text(report, cfg)},"
        f" p_h = {cfg.gate.p_h}, {cfg.episodes_per_round} episodes per round,"
        f" {cfg.finetune_steps} fine-tuning steps between rounds.",
        "",
        "| round | success | action error | coverage | mean width | robot queries | human queries | labels | forward passes / step | ms / step | strategies |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for m in rounds:
        cost = " | ".join(
            "-" if m[k] is None else f"{m[k]:.3f}" for k in ("forward_passes_per_step", "ms_per_step")
        )
        lines.append(
            f"| {m['round']} | {m['success_rate']:.2f} | {m['action_error']:.4f} | {m['coverage']:.3f} | {m['mean_width']:.4f} | "
            f"{m['queries_robot']} | {m['queries_human']} | {m['labels']} | {cost} | {', '.join(m['strategies'])} |"
        )
    if report["group_coverage"]:
        lines += [
            "",
            f"Coverage per score group over the run (target {1 - cfg.conformal.alpha:.2f}): all steps (known in simulation"
            " only), labelled steps, and the 1/p_t-weighted all-step estimate from the labels (what a real robot can report):",
            "",
            "| group | all steps | labelled steps | 1/p-weighted estimate |",
            "| --- | --- | --- | --- |",
        ]
        for name, c in report["group_coverage"].items():
            labelled = "-" if c["labelled"] is None else f"{c['labelled']:.3f}"
            lines.append(f"| {name} | {c['all_steps']:.3f} | {labelled} | {c['weighted']:.3f} |")
    evaluated = [(str(m["round"]), m["autonomous"]) for m in rounds if m.get("autonomous")]
    if report["final_autonomous"]:
        evaluated.append(("final", report["final_autonomous"]))
    if evaluated:
        lines += [
            "",
            f"Autonomous (gate off, the same {cfg.eval_episodes} episode starts each time, scored against the expert of"
            " the round; `round` = the policy deployed in it, `final` = after the last fine-tune):",
            "",
            "| policy of round | expert | success | follows its strategy | action error |",
            "| --- | --- | --- | --- | --- |",
        ]
        for name, a in evaluated:
            lines.append(
                f"| {name} | {a['strategy']} | {a['success_rate']:.2f} | {a['current_strategy_rate']:.2f} | {a['action_error']:.4f} |"
            )
    if interrupted or not report["complete"]:
        lines += [
            "",
            f"**Incomplete**: {len(episodes)} of {cfg.total_episodes} episodes; resume with `--resume=true`.",
        ]
    lines += ["", "![run](report.png)", ""]
    (out / "report.md").write_text("\n".join(lines))
    return report


def plot_report(episodes: list[dict], rounds: list[dict], report: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_u, ax_q, ax_r) = plt.subplots(3, 1, figsize=(10, 9))
    offset, shift_step = 0, None
    colors = {QuerySource.NONE: "tab:gray", QuerySource.ROBOT: "tab:red", QuerySource.HUMAN: "tab:blue"}
    for e in episodes:
        u = np.array(e["uncertainty"])
        t = offset + np.arange(len(u))
        ax_u.plot(t, u, lw=0.8, color="tab:purple")
        src = np.array(e["sources"])
        for s in (QuerySource.ROBOT, QuerySource.HUMAN):
            mask = src == s
            ax_u.plot(t[mask], u[mask], ".", ms=2, color=colors[s])
        if shift_step is None and report["shift_round"] is not None and e["round"] >= report["shift_round"]:
            shift_step = offset
        offset += len(u)
    if report["tau"] is not None:
        ax_u.axhline(report["tau"], color="k", ls="--", lw=1, label=f"tau = {report['tau']:.3f}")
    if shift_step is not None:
        for ax in (ax_u,):
            ax.axvline(shift_step, color="tab:orange", lw=2, label="expert shift")
    ax_u.set_xlabel("control step (all episodes)")
    ax_u.set_ylabel("u_t (interval width)")
    ax_u.legend(loc="upper left", fontsize=8)
    ax_u.set_title("uncertainty u_t; dots: labelled steps (red robot asked, blue human stepped in)")

    idx = np.array([e["episode"] for e in episodes])
    robot = np.array([e["queries_robot"] for e in episodes])
    human = np.array([e["queries_human"] for e in episodes])
    ax_q.bar(idx, robot, color="tab:red", label="robot asked")
    ax_q.bar(idx, human, bottom=robot, color="tab:blue", label="human stepped in")
    if report["shift_round"] is not None:
        first = min((e["episode"] for e in episodes if e["round"] >= report["shift_round"]), default=None)
        if first is not None:
            ax_q.axvline(first - 0.5, color="tab:orange", lw=2)
    ax_q.set_xlabel("episode")
    ax_q.set_ylabel("labelled steps")
    ax_q.legend(loc="upper left", fontsize=8)

    r = [m["round"] for m in rounds]
    ax_r.plot(r, [m["success_rate"] for m in rounds], "o-", label="success rate (deployed, with help)")
    ax_r.plot(r, [m["coverage"] for m in rounds], "s-", label="coverage (all steps, every group at once)")
    ax_r.plot(r, [m["query_rate_robot"] for m in rounds], "x-", color="tab:red", label="robot query rate")
    autonomous = [(m["round"], m["autonomous"]) for m in rounds if m.get("autonomous")]
    if report.get("final_autonomous"):
        autonomous.append((len(rounds), report["final_autonomous"]))  # after the last fine-tune
    if autonomous:
        x = [k for k, _ in autonomous]
        ax_r.plot(
            x,
            [a["success_rate"] for _, a in autonomous],
            "D-",
            color="tab:purple",
            label="autonomous success",
        )
        ax_r.plot(x, [a["current_strategy_rate"] for _, a in autonomous], "v:", color="tab:brown",
                  label="autonomous: follows current strategy")  # fmt: skip
    ax_r.set_ylim(0, 1.05)
    ax_r.set_xlabel(
        "round (autonomous points: the policy deployed in that round; last: after the final fine-tune)"
    )
    ax2 = ax_r.twinx()
    ax2.plot(
        r,
        [m["action_error"] for m in rounds],
        "^--",
        color="tab:green",
        label="action error to current expert",
    )
    ax2.set_ylabel("action error")
    if report["shift_round"] is not None:
        ax_r.axvline(report["shift_round"] - 0.5, color="tab:orange", lw=2)
    lines = ax_r.get_legend_handles_labels()
    lines2 = ax2.get_legend_handles_labels()
    ax_r.legend(lines[0] + lines2[0], lines[1] + lines2[1], loc="lower left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
