"""lerobot-conformal-bench: every gate on the same tasks, paired seeds, raw records.

    lerobot-conformal-bench --tier=smoke                       # minutes: the main context, tiny
    lerobot-conformal-bench --tier=full --workers=2            # hours; kill and rerun to continue
    lerobot-conformal-bench --tier=full --dry_run=true         # list the cells in priority order
    lerobot-conformal-bench --tier=full --only='[sudden/p_h_0.2]' --max_runs=45

Each cell is a normal lerobot-conformal-dagger run under --output_dir; the records file
(one JSON object per run and round) is rebuilt after every finished run. Summaries and plots:
`python scripts/bench_summary.py <records>`.
"""

import logging
import sys

import draccus

from lerobot_conformal.benchmark import BenchConfig, run_grid, select
from lerobot_conformal.scripts._cli import run_readably


def main() -> None:
    run_readably(run)


@draccus.wrap()
def run(cfg: BenchConfig) -> None:
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(message)s")
    cells = select(cfg)
    if cfg.dry_run:
        for i, cell in enumerate(cells):
            print(f"{i:4d}  {cell.name}")
        print(f"{len(cells)} cells")
        return
    try:
        result = run_grid(cfg)
    except KeyboardInterrupt:
        print(
            f"\ninterrupted; rerun the same command to continue (finished runs are kept in {cfg.output_dir})",
            file=sys.stderr,
        )
        sys.exit(130)
    print(f"{result['done']} finished runs in {result['records']}")
    for name, error in result["failed"].items():
        print(f"failed: {name}: {error}", file=sys.stderr)
    if result["failed"]:
        sys.exit(1)


if __name__ == "__main__":
    main()
