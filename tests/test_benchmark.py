"""The gate benchmark grid: every cell is a valid run, the grid is paired, and the smoke tier
runs, resumes and writes the raw records (slow)."""

from __future__ import annotations

import json
from collections import Counter

import pytest

from lerobot_conformal.benchmark import RECORD_FIELDS, BenchConfig, cell_config, grid, run_grid
from lerobot_conformal.dagger.gates import gate_names


def test_every_full_cell_is_a_valid_run_and_the_main_context_is_paired_over_five_seeds(tmp_path):
    cells = grid("full")
    assert len({c.name for c in cells}) == len(cells)  # one directory per cell
    for cell in cells:
        cfg = cell_config(cell, "full", tmp_path / "x", tmp_path / "bases")
        assert cfg.gate.type == cell.gate and cfg.seed == cell.seed and cfg.shift.kind == cell.shift
    main = [c for c in cells[: 9 * 5]]
    assert {(c.shift, c.p_h if c.gate != "never" else 0.2, c.budget_mode) for c in main} == {
        ("sudden", 0.2, "own")
    }
    per_seed = Counter(c.seed for c in main)
    assert sorted(per_seed) == [0, 1, 2, 3, 4] and set(per_seed.values()) == {len(gate_names())}
    # the contexts the paper compares are all there
    assert {c.shift for c in cells} == {"none", "sudden", "gradual", "environment"}
    assert {c.p_h for c in cells if c.gate != "never"} >= {0.2, 0.5, 0.9}


@pytest.mark.slow
def test_the_smoke_tier_runs_resumes_and_writes_paired_records(tmp_path):
    cfg = BenchConfig(tier="smoke", output_dir=tmp_path / "bench", max_runs=3)
    first = run_grid(cfg, progress=False)
    assert first["done"] == 3 and not first["failed"]
    done = run_grid(BenchConfig(tier="smoke", output_dir=tmp_path / "bench"), progress=False)
    assert done["done"] == len(gate_names()) and not done["failed"]
    log = [json.loads(line) for line in (tmp_path / "bench" / "bench_log.jsonl").read_text().splitlines()]
    assert len(log) == len(gate_names())  # the three finished runs were not run again
    records = [
        json.loads(line) for line in (tmp_path / "bench" / "dagger_records.jsonl").read_text().splitlines()
    ]
    assert all(set(RECORD_FIELDS) <= set(r) for r in records)
    assert {r["gate"] for r in records} == set(gate_names())
    assert len(records) == len(gate_names()) * 3  # 2 deployed rounds + the final policy per run
    assert any(r["shifted"] for r in records) and any(not r["shifted"] for r in records)
    # paired: every gate started from the very same base (one cache entry)
    assert len([p for p in (tmp_path / "bench" / "bases").iterdir() if p.is_dir()]) == 1
