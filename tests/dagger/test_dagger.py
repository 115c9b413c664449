"""The ConformalDAgger loop end to end on a small config (tiny ACT, few episodes)."""

from __future__ import annotations

import json

import draccus
import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from lerobot_conformal.dagger.config import DaggerConfig, ExpertShift
from lerobot_conformal.dagger.gates import ConformalGateConfig
from lerobot_conformal.dagger.loop import run_dagger
from lerobot_conformal.policies.conformal.configuration_conformal import AskRule


def load_deployment(cfg):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset(cfg.dataset.repo_id, root=cfg.output_dir / "dataset")


def test_dataset_has_every_episode_and_the_deployment_features(small_run):
    cfg, report = small_run
    dataset = load_deployment(cfg)
    assert dataset.num_episodes == cfg.total_episodes
    for key in ("intervention", "policy_action", "interval_lo", "interval_hi", "uncertainty", "query_source",
                "label_probability", "robot_query_probability", "covered", "episode_success",
                "observation.state", "observation.environment_state", "action"):  # fmt: skip
        assert key in dataset.features, key
    assert dataset.features["intervention"] == {"dtype": "bool", "shape": (1,), "names": None}
    assert sum(m["steps"] for m in report["rounds"]) == dataset.num_frames


def test_interventions_are_exactly_the_labelled_steps_and_p_t_matches_the_gate(small_run):
    cfg, _ = small_run
    frames = load_deployment(cfg).hf_dataset.with_format("numpy")
    intervention = np.asarray(frames["intervention"]).reshape(-1).astype(bool)
    source = np.asarray(frames["query_source"]).reshape(-1)
    np.testing.assert_array_equal(intervention, source > 0)
    u = np.asarray(frames["uncertainty"]).reshape(-1)
    p_r = np.asarray(frames["robot_query_probability"]).reshape(-1)
    p_t = np.asarray(frames["label_probability"]).reshape(-1)
    np.testing.assert_array_equal(p_r, (u > cfg.gate.tau).astype(np.float32))  # the hard rule
    np.testing.assert_allclose(p_t, 1 - (1 - p_r) * (1 - cfg.gate.p_h), rtol=1e-6)
    # A robot query happens only where p_r = 1; a human one only where the robot did not ask.
    assert np.all(p_r[source == 1] == 1.0) and np.all(p_r[source == 2] == 0.0)
    # The executed action is the expert's on intervened steps, the policy's elsewhere.
    action, policy_action = np.asarray(frames["action"]), np.asarray(frames["policy_action"])
    np.testing.assert_allclose(action[~intervention], policy_action[~intervention], atol=1e-6)
    assert intervention.any() and (~intervention).any()


def test_metrics_report_and_figure(small_run):
    cfg, report = small_run
    metrics = json.loads((cfg.output_dir / "metrics.json").read_text())
    assert metrics["shift_round"] == 1 and len(metrics["rounds"]) == cfg.rounds
    for m in metrics["rounds"]:
        for key in ("round", "episodes", "steps", "success_rate", "action_error", "coverage", "mean_width",
                    "queries_robot", "queries_human", "labels"):  # fmt: skip
            assert key in m
        assert m["labels"] == m["queries_robot"] + m["queries_human"]
    assert (cfg.output_dir / "report.png").stat().st_size > 10_000
    assert "report.png" in (cfg.output_dir / "report.md").read_text()


def test_rerun_recording_has_one_entry_per_loop_step(small_run, read_rrd):

    cfg, report = small_run
    entries = read_rrd(cfg.output_dir / "run.rrd")
    steps = sorted(row["step"] for row in entries["/plots/uncertainty/u"] if row.get("step") is not None)
    assert steps == list(range(sum(m["steps"] for m in report["rounds"])))
    assert {row["episode"] for row in entries["/world/tube"] if row.get("episode") is not None} == set(
        range(cfg.total_episodes)
    )


def test_fine_tuning_changes_weights_and_re_warm_starts_the_trackers(small_run):
    cfg, report = small_run
    checkpoints = cfg.output_dir / "checkpoints"
    state = json.loads((cfg.output_dir / "state.json").read_text())
    # A round can re-warm-start only when its held-out episode brought labels.
    for m in report["rounds"]:
        heldout = state.get("heldout", {}).get(str(m["round"]), [])
        assert m["recalibrated"] in ((True, False) if heldout else (None,)), m["round"]
        assert all(state["train_rounds"][i] == m["round"] for i in heldout)
    r = next(m["round"] for m in report["rounds"] if m["recalibrated"])
    deployed = load_file(checkpoints / f"round_{r:02d}_deployed" / "model.safetensors")
    tuned = load_file(checkpoints / f"round_{r:02d}" / "model.safetensors")
    assert any(not torch.equal(deployed[k], tuned[k]) for k in deployed if k.startswith("base."))
    # The quantiles moved; counters and warm start were kept.
    q_keys = [k for k in deployed if k.startswith("iqt_state.") and k.endswith("__q")]
    kept = [
        k for k in deployed if k.startswith("iqt_state.") and ("labels" in k or "steps" in k or "q0" in k)
    ]
    assert q_keys and kept
    assert any(not torch.equal(deployed[k], tuned[k]) for k in q_keys)
    assert all(torch.equal(deployed[k], tuned[k]) for k in kept)
    # ... and the trackers did learn during the rounds (labels arrived).
    initial = load_file(checkpoints / "initial" / "model.safetensors")
    assert any(not torch.equal(initial[k], deployed[k]) for k in q_keys)


def test_resume_after_an_interruption_inside_the_loop(tmp_path, monkeypatch, small_config):
    from lerobot_conformal.dagger import loop

    cfg = small_config(tmp_path / "run", rounds=2, episodes_per_round=2)
    original_episode = loop.run_episode

    def interrupted_in_episode_two(*args, **kwargs):
        index, expert = args[1], args[0].expert
        if index == 2:  # a Ctrl-C five steps into the third deployment episode
            calls = {"n": 0}
            act = expert.act

            def act_then_interrupt(obs):
                calls["n"] += 1
                if calls["n"] > 5:
                    raise KeyboardInterrupt
                return act(obs)

            expert.act = act_then_interrupt
        return original_episode(*args, **kwargs)

    monkeypatch.setattr(loop, "run_episode", interrupted_in_episode_two)
    with pytest.raises(KeyboardInterrupt):
        run_dagger(cfg, progress=False)
    state = json.loads((cfg.output_dir / "state.json").read_text())
    assert state["next_episode"] == 2
    assert load_deployment(cfg).num_episodes == 2  # finalized, readable, nothing partial
    assert "Incomplete" in (cfg.output_dir / "report.md").read_text()
    monkeypatch.setattr(loop, "run_episode", original_episode)
    resumed = small_config(tmp_path / "run", rounds=2, episodes_per_round=2, resume=True)
    report = run_dagger(resumed, progress=False)
    assert report["complete"]
    episodes = [
        json.loads(line)["episode"] for line in (cfg.output_dir / "episodes.jsonl").read_text().splitlines()
    ]
    assert episodes == list(range(cfg.total_episodes))  # none lost, none twice
    assert load_deployment(cfg).num_episodes == cfg.total_episodes


def test_bad_settings_fail_before_anything_runs(tmp_path, small_config):
    with pytest.raises(ValueError, match="p_h"):
        ConformalGateConfig(p_h=1.5)
    with pytest.raises(ValueError, match="tau"):
        AskRule(tau=-1.0)
    with pytest.raises(ValueError, match="unknown strategy 'under'"):
        run_dagger(small_config(tmp_path / "x", shift=ExpertShift(before="under")), progress=False)
    assert not (tmp_path / "x").exists()
    with pytest.raises(Exception, match="oracle"):
        draccus.decode(DaggerConfig, {"gate": {"type": "oracle"}})


@pytest.mark.slow
def test_the_embedded_default_is_quiet_before_the_shift_loud_at_it_and_autonomous_after(tmp_path):
    """The goals of the method on the embedded default (about 6 minutes on 2 cores)."""
    cfg = DaggerConfig(output_dir=tmp_path / "default")
    report = run_dagger(cfg, progress=False)
    rounds, s = report["rounds"], report["shift_round"]
    pre, first, last = (rounds[i]["query_rate_robot"] for i in (s - 1, s, -1))
    assert pre <= 0.10, pre
    assert first >= max(3 * pre, 0.25), (pre, first)
    assert last <= 0.15, last
    final = report["final_autonomous"]
    assert final["success_rate"] >= 0.8 and final["current_strategy_rate"] >= 0.8, final
    for group, coverage in report["group_coverage"].items():
        assert abs(coverage["all_steps"] - (1 - cfg.conformal.alpha)) <= 0.05, (group, coverage)
