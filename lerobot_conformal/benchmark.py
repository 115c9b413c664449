"""The gate benchmark: a grid of `lerobot-conformal-dagger` runs and their raw records.

Every cell of the grid is a normal deployment run (its own output directory under the
grid's, resumable). Cells are paired: runs that differ only in the gate, its threshold or
p_h share the seed, hence the demos and base policy (one `--policy.cache_dir` for the grid),
the environment starts and the human's coin stream. After every finished run the records
file is rebuilt from all finished runs: one JSON object per (world, policy, gate, shift, p_h,
seed, budget mode, round), rounds 0..R-1 for the policies deployed in each round and round R
for the policy after the last fine-tune (labels 0 there).

Tiers: `smoke` (a tiny version of the main context, minutes) and `full` (docs/benchmarks.md
says what it holds and what was trimmed). Cells run in priority order, the main context first,
so a grid stopped early has its most important part.
"""

from __future__ import annotations

import json
import logging
import shutil
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from lerobot_conformal.dagger.config import DaggerConfig, ExpertShift, PolicySource
from lerobot_conformal.dagger.gates import GateConfig, gate_names
from lerobot_conformal.envs.worlds import get_world

logger = logging.getLogger(__name__)

TIERS = ("smoke", "full")
SHIFTS = ("none", "sudden", "gradual", "environment")
RECORD_FIELDS = (
    "world", "policy", "gate", "shift", "p_h", "seed", "round", "shifted", "budget_mode", "labels", "robot_queries",
    "human_queries", "coverage", "mean_width", "autonomous_success", "current_strategy_rate", "autonomous_action_error",
    "forward_passes_per_step", "ms_per_step", "threshold",
)  # fmt: skip


@dataclass(frozen=True)
class Cell:
    """One run of the grid."""

    world: str
    policy: str  # act | diffusion
    gate: str
    shift: str
    p_h: float
    seed: int
    budget_mode: str = "own"  # own thresholds, target_rate_<r> (matched start), tau_scale_<k>, novelty_<q>
    gate_overrides: tuple = ()  # (flag, value) pairs for the gate config

    @property
    def name(self) -> str:
        return f"{self.world}-{self.policy}/{self.shift}/p_h_{self.p_h}/{self.gate}-{self.budget_mode}/seed_{self.seed}"


@dataclass
class BenchConfig:
    tier: str = "smoke"
    output_dir: Path = Path("outputs/bench")
    # The raw records (rebuilt after every finished run); None: <output_dir>/dagger_records.jsonl.
    records: Path | None = None
    workers: int = 1  # runs in parallel (each is one process; 2 cores here: 1 or 2)
    max_runs: int | None = None  # stop after this many cells (in priority order); None: all
    only: list[str] = field(default_factory=list)  # keep cells whose name contains every one of these
    dry_run: bool = False  # list the cells and stop

    def __post_init__(self) -> None:
        if self.tier not in TIERS:
            raise ValueError(f"tier must be one of {TIERS}, got {self.tier!r}")
        if self.workers < 1:
            raise ValueError(f"workers must be >= 1, got {self.workers}")
        self.output_dir = Path(self.output_dir)
        if self.records is None:
            self.records = self.output_dir / "dagger_records.jsonl"
        self.records = Path(self.records)


# --------------------------------------------------------------------------- the grid
def grid(tier: str) -> list[Cell]:
    """Every cell of a tier, in priority order."""
    gates = gate_names()
    if tier == "smoke":
        return [Cell("conformal_reach", "act", g, "sudden", 0.0 if g == "never" else 0.2, 0) for g in gates]
    seeds = range(5)
    cells: list[Cell] = []

    def add(world, policy, shift, p_h, gate_list, budget="own", overrides=()):
        for seed in seeds:
            for g in gate_list:
                cells.append(
                    Cell(world, policy, g, shift, 0.0 if g == "never" else p_h, seed, budget, overrides)
                )

    # 1. The main context: reach + ACT, sudden expert shift, p_h = 0.2, every gate's own rule.
    add("conformal_reach", "act", "sudden", 0.2, gates)
    # 2. No shift (does anyone spend labels for nothing?), then drift and environment shift.
    for shift in ("none", "gradual", "environment"):
        add("conformal_reach", "act", shift, 0.2, gates)
    # 3. Matched start: every thresholded gate steered to a 5% robot label rate in round 0.
    thresholded = ["conformal", "random", "safe", "lazy", "ensemble", "thrifty"]
    add("conformal_reach", "act", "sudden", 0.2, thresholded, "target_rate_0.05", (("target_rate", 0.05),))
    # 4. The paper's other human rates.
    for p_h in (0.5, 0.9):
        add("conformal_reach", "act", "sudden", p_h, gates)
    # 5. The tau sweep: the paper's 0.03..0.21 is 1x..7x its smallest value; ours is tau_scale
    # 1..7 x the warm-start u_t. Ensemble's doubt threshold as quantiles of its held-out doubt.
    for k in (1, 2, 4, 5, 6, 7):  # 3 is the default, in the main context
        add(
            "conformal_reach",
            "act",
            "sudden",
            0.2,
            ["conformal"],
            f"tau_scale_{k}",
            (("tau_scale", float(k)),),
        )
    for q in (0.9, 0.999):  # 0.99 is the default
        add("conformal_reach", "act", "sudden", 0.2, ["ensemble"], f"novelty_{q}", (("novelty_quantile", q),))
    # 6. The budget sweep (labels against post-shift error): target rates.
    for r in (0.02, 0.1, 0.2, 0.4):  # 0.05 is view 3
        add("conformal_reach", "act", "sudden", 0.2, thresholded, f"target_rate_{r}", (("target_rate", r),))
    # 7. Smaller grids: reach + Diffusion, panda_pick + ACT (sudden shift, p_h 0.2).
    small = ["conformal", "human", "ensemble", "lazy", "never"]
    add("conformal_reach", "diffusion", "sudden", 0.2, small)
    add("panda_pick", "act", "sudden", 0.2, small)
    return list(dict.fromkeys(cells))  # `never` ignores p_h: its cell of another p_h is the same run


def cell_config(cell: Cell, tier: str, out: Path, cache: Path) -> DaggerConfig:
    """The DaggerConfig of a cell: the project defaults plus what the cell varies."""
    gate_cls = GateConfig.get_choice_class(cell.gate)
    gate_kwargs: dict[str, Any] = {"p_h": cell.p_h, **dict(cell.gate_overrides)}
    before, after = get_world(cell.world).strategies[:2]  # the expert's first two ways (reach: left, right)
    shift = ExpertShift(kind=cell.shift, before=before, after=after, at_episode=40)
    if cell.shift == "gradual":
        shift = replace(shift, duration=40)  # the new way takes over across two rounds
    policy = PolicySource(type=cell.policy, cache_dir=str(cache))
    kwargs: dict[str, Any] = {}
    if tier == "smoke":
        shift = replace(shift, at_episode=2)
        policy = replace(policy, demos=8, calibration_demos=2, train_steps=60, chunk_size=5, dim_model=32)
        kwargs = dict(rounds=2, episodes_per_round=2, finetune_steps=5, eval_episodes=2, recalibration_every=2,
                      recalibration_min_pairs=1, batch_size=8)  # fmt: skip
        if cell.gate == "ensemble":
            gate_kwargs.update(members=3, classifier_steps=50)
        if cell.gate == "thrifty":
            gate_kwargs.update(members=3)
        if cell.gate in ("safe", "lazy"):
            gate_kwargs.update(classifier_steps=50)
        if cell.gate == "thrifty":
            gate_kwargs.update(q_steps=50)
    return DaggerConfig(
        world=cell.world,
        shift=shift,
        policy=policy,
        gate=gate_cls(**gate_kwargs),
        output_dir=out,
        seed=cell.seed,
        **kwargs,
    )


# --------------------------------------------------------------------------- records
def run_records(cell: Cell, cfg: DaggerConfig, report: dict) -> list[dict]:
    """The records of a finished run (one per deployed round, plus the final policy)."""
    records = []
    rounds = {m["round"]: m for m in report["rounds"]}
    for r in range(cfg.rounds + 1):
        m = rounds.get(r)
        autonomy = m.get("autonomous") if m is not None else report.get("final_autonomous")
        strategy, layout = cfg.regime(r)
        records.append({
            "world": cell.world, "policy": cell.policy, "gate": cell.gate, "shift": cell.shift, "p_h": cell.p_h,
            "seed": cell.seed, "round": r, "final": m is None, "budget_mode": cell.budget_mode,
            "shifted": strategy != cfg.shift.before or tuple(layout) != (0.0, 0.0),
            "labels": m["labels"] if m else 0, "robot_queries": m["queries_robot"] if m else 0,
            "human_queries": m["queries_human"] if m else 0, "steps": m["steps"] if m else 0,
            "coverage": m["coverage"] if m else None, "mean_width": m["mean_width"] if m else None,
            "action_error": m["action_error"] if m else None,
            "autonomous_success": autonomy["success_rate"] if autonomy else None,
            "current_strategy_rate": autonomy["current_strategy_rate"] if autonomy else None,
            "autonomous_action_error": autonomy["action_error"] if autonomy else None,
            "forward_passes_per_step": m["forward_passes_per_step"] if m else None,
            "ms_per_step": m["ms_per_step"] if m else None, "threshold": report.get("threshold"),
        })  # fmt: skip
    return records


def finished_report(out: Path) -> dict | None:
    path = out / "metrics.json"
    if not path.exists():
        return None
    report = json.loads(path.read_text())
    return report if report.get("complete") else None


def write_records(cfg: BenchConfig, cells: list[Cell]) -> int:
    """Rebuild the records file from every finished run of the grid (atomic); returns how
    many runs it holds."""
    lines, runs = [], 0
    for cell in cells:
        out = cfg.output_dir / cell.name
        report = finished_report(out)
        if report is None:
            continue
        runs += 1
        for record in run_records(cell, cell_config(cell, cfg.tier, out, cfg.output_dir / "bases"), report):
            lines.append(json.dumps(record, sort_keys=True))
    cfg.records.parent.mkdir(parents=True, exist_ok=True)
    tmp = cfg.records.with_suffix(".tmp")
    tmp.write_text("\n".join(lines) + ("\n" if lines else ""))
    tmp.replace(cfg.records)
    return runs


# --------------------------------------------------------------------------- running
def run_cell(cell: Cell, tier: str, root: Path) -> None:
    """Run (or resume) one cell in this process."""
    import datasets

    from lerobot_conformal.dagger.loop import run_dagger

    datasets.disable_progress_bars()
    out = root / cell.name
    if finished_report(out) is not None:
        return
    cfg = cell_config(cell, tier, out, root / "bases")
    cfg.resume = (out / "state.json").exists()
    if not cfg.resume and out.exists():  # a run that died before its first state.json
        shutil.rmtree(out)
    run_dagger(cfg, progress=False)


def run_cell_process(job: tuple[Cell, str, Path]) -> tuple[str, float, str | None]:
    """Run one cell in its own Python process (a crash or a leak stays there, and lerobot's
    trainer may start its loader workers); returns (name, seconds, error or None)."""
    cell, tier, root = job
    started = time.perf_counter()
    log = root / "logs" / (cell.name.replace("/", "__") + ".log")  # beside the run: its dir starts empty
    log.parent.mkdir(parents=True, exist_ok=True)
    argv = [sys.executable, "-m", "lerobot_conformal.benchmark", json.dumps(asdict(cell)), tier, str(root)]
    with log.open("a") as handle:
        done = subprocess.run(argv, stdout=handle, stderr=subprocess.STDOUT)
    error = None
    if done.returncode != 0:
        lines = log.read_text(errors="replace").strip().splitlines()
        error = f"exit {done.returncode}: {lines[-1] if lines else ''} (see {log})"
    return cell.name, time.perf_counter() - started, error


def select(cfg: BenchConfig) -> list[Cell]:
    cells = [c for c in grid(cfg.tier) if all(s in c.name for s in cfg.only)]
    return cells[: cfg.max_runs] if cfg.max_runs is not None else cells


def run_grid(cfg: BenchConfig, progress: bool = True) -> dict:
    """Run every selected cell not finished yet; returns {"done", "failed", "records"}."""
    from tqdm import tqdm

    cells = select(cfg)
    todo = [c for c in cells if finished_report(cfg.output_dir / c.name) is None]
    cfg.output_dir.mkdir(parents=True, exist_ok=True)
    failed: dict[str, str] = {}
    bar = tqdm(
        total=len(cells),
        initial=len(cells) - len(todo),
        desc=f"bench {cfg.tier}",
        unit="run",
        disable=not progress,
    )
    jobs = [(c, cfg.tier, cfg.output_dir) for c in todo]
    # Bases (and ensemble members) are cached per seed: the first run of a seed builds them,
    # later ones wait on the cache lock and reuse them.
    log = cfg.output_dir / "bench_log.jsonl"
    with ThreadPoolExecutor(max_workers=cfg.workers) as pool:
        try:
            futures = [pool.submit(run_cell_process, job) for job in jobs]
            for future in as_completed(futures):  # record each run as soon as it is done
                name, seconds, error = future.result()
                with log.open("a") as f:
                    f.write(json.dumps({"cell": name, "seconds": round(seconds, 1), "error": error}) + "\n")
                if error:
                    failed[name] = error
                write_records(cfg, cells)
                bar.update(1)
                bar.set_postfix(last=f"{seconds / 60:.1f} min", failed=len(failed))
        finally:
            pool.shutdown(wait=False, cancel_futures=True)  # a Ctrl-C does not start the queued runs
            bar.close()
    return {"done": write_records(cfg, cells), "failed": failed, "records": str(cfg.records)}


if __name__ == "__main__":  # one cell, in its own process (run_cell_process)
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(message)s")
    fields = json.loads(sys.argv[1])
    fields["gate_overrides"] = tuple(tuple(pair) for pair in fields["gate_overrides"])
    run_cell(Cell(**fields), sys.argv[2], Path(sys.argv[3]))
