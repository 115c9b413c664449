"""The ready configs in configs/ parse into DaggerConfig, and (slow) each one runs."""

from __future__ import annotations

from pathlib import Path

import draccus
import pytest

from lerobot_conformal.dagger.config import DaggerConfig

CONFIG_DIR = Path(__file__).resolve().parents[2] / "configs"
CONFIGS = sorted(CONFIG_DIR.glob("*.yaml"))


def parse(path: Path, *overrides: str) -> DaggerConfig:
    return draccus.parse(DaggerConfig, config_path=str(path), args=list(overrides))


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.stem)
def test_config_parses(path):
    cfg = parse(path)
    assert cfg.world in ("conformal_reach", "panda_pick")
    assert cfg.rounds >= 1 and cfg.policy.type in ("act", "diffusion")


def test_reach_act_config_is_the_embedded_default():
    written, embedded = parse(CONFIG_DIR / "reach_act.yaml"), DaggerConfig()
    for field in (
        "world",
        "rounds",
        "episodes_per_round",
        "finetune_steps",
        "finetune_recency",
        "recalibration_every",
        "eval_episodes",
    ):
        assert getattr(written, field) == getattr(embedded, field)
    assert (written.shift.kind, written.shift.before, written.shift.after, written.shift.at_episode) == (
        embedded.shift.kind, embedded.shift.before, embedded.shift.after, embedded.shift.at_episode)  # fmt: skip
    assert (written.gate.p_h, written.gate.tau_scale, written.conformal.lr) == (
        embedded.gate.p_h,
        embedded.gate.tau_scale,
        embedded.conformal.lr,
    )
    assert (
        written.policy.train_steps == embedded.policy.train_steps
        and written.policy.demos == embedded.policy.demos
    )
    assert written.policy.demo_noise == embedded.policy.demo_noise


@pytest.mark.slow
@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.stem)
def test_config_runs(path, tmp_path):
    from lerobot_conformal.dagger.loop import run_dagger

    cfg = parse(path, f"--output_dir={tmp_path / 'run'}", "--rounds=2", "--episodes_per_round=2", "--shift.at_episode=2",
                "--policy.demos=6", "--policy.calibration_demos=2", "--policy.train_steps=30", "--finetune_steps=5")  # fmt: skip
    report = run_dagger(cfg, progress=False)
    assert report["complete"] and len(report["rounds"]) == 2
