"""The gates of `--gate.type=NAME`: each rule on hand-made steps, their models' training, and
every gate end to end (a tiny run, and a resume of a gate with trained models)."""

from __future__ import annotations

import json
from pathlib import Path

import draccus
import numpy as np
import pytest
import torch

from lerobot_conformal.dagger.baselines import (
    EnsembleGateConfig,
    LazyGateConfig,
    SafeGateConfig,
    ThriftyGateConfig,
    _transitions_of,
)  # fmt: skip
from lerobot_conformal.dagger.config import DaggerConfig, DeploymentConformal
from lerobot_conformal.dagger.gate_models import MLPHead, Transitions, train_classifier, train_q_networks
from lerobot_conformal.dagger.gates import (
    ConformalGateConfig,
    GateConfig,
    RandomGateConfig,
    StepContext,
    gate_names,
)
from lerobot_conformal.policies.conformal.configuration_conformal import AskRule

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
ALL_GATES = ["always", "conformal", "ensemble", "human", "lazy", "never", "random", "safe", "thrifty"]


def step(features=(0.0, 0.0), prediction=(0.0, 0.0), u=0.0) -> StepContext:
    batch = {"observation.state": torch.tensor([features], dtype=torch.float32)}
    prediction = np.asarray(prediction, dtype=np.float64)
    return StepContext(0, dict(batch), batch, prediction, prediction - 1, prediction + 1, u, None)


class Members:
    """Stands in for EnsembleMembers: fixed member actions (the rule is what is tested)."""

    def __init__(self, actions):
        self.actions = np.asarray(actions, dtype=np.float64)
        self.forward_passes = 0

    def act(self, observation):
        return self.actions

    def reset(self):
        pass


def trained_classifier(seed=0) -> MLPHead:
    """P(safe) high for features[0] < 0, low for > 0."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1, 1, size=(512, 2)).astype(np.float32)
    head = MLPHead(2)
    train_classifier(head, x, (x[:, 0] < 0).astype(np.float32), steps=300, seed=seed)
    return head


def test_every_gate_is_a_registered_choice_with_its_own_flags():
    assert gate_names() == ALL_GATES
    cfg = draccus.parse(DaggerConfig, args=["--gate.type=thrifty", "--gate.alpha_h=0.05", "--gate.p_h=0.5"])
    assert isinstance(cfg.gate, ThriftyGateConfig) and (cfg.gate.alpha_h, cfg.gate.p_h) == (0.05, 0.5)
    # without --gate.type the default gate keeps its own flags
    cfg = draccus.parse(DaggerConfig, args=["--gate.p_h=0.5", "--gate.tau_scale=2.0"])
    assert isinstance(cfg.gate, ConformalGateConfig) and cfg.gate.tau_scale == 2.0
    with pytest.raises(ValueError, match="target_rate"):
        GateConfig.get_choice_class("human")(target_rate=0.1)  # nothing to calibrate
    assert GateConfig.get_choice_class("never")(p_h=0.2).p_h == 0.0  # forced, with a warning


@pytest.mark.parametrize("name", ALL_GATES)
@pytest.mark.parametrize("config", sorted(p.name for p in CONFIGS.glob("*.yaml")))
def test_every_gate_runs_on_every_shipped_config(config, name):
    from lerobot_conformal.dagger.config import retarget_gate

    cfg = draccus.parse(
        DaggerConfig, args=retarget_gate([f"--config_path={CONFIGS / config}", f"--gate.type={name}"])
    )
    assert cfg.gate.type == name
    if name not in ("never",):
        assert cfg.gate.p_h > 0  # the file's shared settings are kept


def test_conformal_tau_is_resolved_once_and_written_into_the_policy(small_run, tmp_path):
    from lerobot_conformal.dagger.bootstrap import load_policy
    from lerobot_conformal.dagger.gates import GateSetup

    cfg, _ = small_run
    policy, pre, _ = load_policy(cfg.output_dir / "checkpoints" / "initial")
    setup = GateSetup(
        policy=policy, preprocessor=pre, directory=tmp_path, seed=0, batch_size=8, finetune_steps=0
    )
    given = ConformalGateConfig(tau=0.7, rule="soft", beta=0.2).build()
    given.prepare(setup)
    assert given.threshold == 0.7 and (policy.config.conformal.ask.tau, policy.config.conformal.ask.rule) == (
        0.7,
        "soft",
    )
    u0 = policy.intervals.uncertainty_at(0, policy.config.conformal.uncertainty)
    scaled = ConformalGateConfig(tau_scale=2.0).build()
    scaled.prepare(setup)
    assert u0 > 0 and scaled.threshold == pytest.approx(2.0 * u0)
    with pytest.raises(ValueError, match="conformal.ask"):
        DaggerConfig(conformal=DeploymentConformal(ask=AskRule(tau=0.3)), output_dir=tmp_path / "x")


def test_conformal_hard_and_soft_rules_read_u_against_tau():
    hard = ConformalGateConfig(rule="hard", tau=0.5).build()
    hard.threshold = 0.5
    assert hard.query_probability(step(u=0.49)) == 0.0 and hard.query_probability(step(u=0.51)) == 1.0
    soft = ConformalGateConfig(rule="soft", tau=0.5, beta=0.1).build()
    soft.threshold = 0.5
    assert soft.query_probability(step(u=0.5)) == pytest.approx(0.5)
    assert soft.query_probability(step(u=0.8)) == pytest.approx(1 / (1 + np.exp(-3.0)))


def test_target_rate_steers_the_robot_label_rate_in_round_0_and_keeps_the_threshold_after():
    """The controller tracks the measured robot-label rate (segments included), not the rate
    at which the score crosses the threshold."""
    rng = np.random.default_rng(0)
    gate = ConformalGateConfig(target_rate=0.1).build()
    gate.threshold = 5.0  # far too high: it must come down
    segment, labelled = 0, []
    for _ in range(4000):  # a switching rule: every ask holds the expert for 3 steps
        u = float(rng.exponential(1.0))
        if segment == 0 and gate.query_probability(step(u=u)) == 1.0:
            segment = 3
        robot = segment > 0
        segment = max(segment - 1, 0)
        gate.end_step(step(u=u), np.zeros(2), np.zeros(2) if robot else None, 1 if robot else 0)
        labelled.append(robot)
    assert abs(np.mean(labelled[-2000:]) - 0.1) < 0.02, np.mean(labelled[-2000:])
    frozen = gate.threshold
    gate.start_round(1)
    gate.end_step(step(u=9.0), np.zeros(2), np.zeros(2), 1)
    assert gate.threshold == frozen
    assert RandomGateConfig(target_rate=0.3).build().query_probability(step()) == 0.3


def test_safe_asks_where_its_classifier_says_unsafe_and_hands_back_where_safe():
    gate = SafeGateConfig().build()
    gate.safety.head = trained_classifier()
    assert gate.query_probability(step(features=(0.8, 0.0))) == 1.0
    assert gate.query_probability(step(features=(-0.8, 0.0))) == 0.0
    assert not gate.hand_back(step(features=(0.8, 0.0)), np.zeros(2))
    assert gate.hand_back(step(features=(-0.8, 0.0)), np.zeros(2))


def test_lazy_switches_like_safe_but_hands_back_on_the_measured_discrepancy():
    gate = LazyGateConfig(return_factor=0.25).build()
    gate.safety.head, gate.safety.tau_safe = trained_classifier(), 0.4
    assert gate.query_probability(step(features=(0.8, 0.0))) == 1.0
    # a safe-looking state is not enough: the label must be close to the robot's prediction
    assert not gate.hand_back(
        step(features=(-0.8, 0.0), prediction=(0.0, 0.0)), np.array([0.4, 0.0])
    )  # 0.16 > 0.1
    assert gate.hand_back(
        step(features=(0.8, 0.0), prediction=(0.0, 0.0)), np.array([0.3, 0.0])
    )  # 0.09 < 0.1


def test_ensemble_asks_on_doubt_across_its_members_or_where_its_classifier_says_unsafe():
    for safety in (False, True):
        gate = EnsembleGateConfig(members=3, safety=safety).build()
        gate.chi = 0.01
        gate.safety.head = trained_classifier()
        gate.ensemble.members = Members([[0.0, 0.0], [0.0, 0.0]])
        agree = step(features=(-0.8, 0.0), prediction=(0.0, 0.0))
        gate.begin_step(agree)
        assert gate.ensemble.doubt() == 0.0 and gate.query_probability(agree) == 0.0
        unsafe_but_agreed = step(features=(0.8, 0.0), prediction=(0.0, 0.0))
        gate.begin_step(unsafe_but_agreed)
        assert gate.query_probability(unsafe_but_agreed) == (1.0 if safety else 0.0)
        gate.ensemble.members = Members([[1.0, 0.0], [-1.0, 0.0]])
        disagree = step(features=(-0.8, 0.0), prediction=(0.0, 0.0))
        gate.begin_step(disagree)
        assert gate.ensemble.doubt() == pytest.approx(np.var([0, 1, -1]) / 2)
        assert gate.query_probability(disagree) == 1.0
        assert gate.hand_back(disagree, np.zeros(2))  # hands back after the handover


def test_thrifty_novelty_risk_hand_back_and_its_per_episode_refit():
    gate = ThriftyGateConfig(members=2, alpha_h=0.1).build()
    gate.ensemble.members = Members([[0.0, 0.0]])
    gate.beta_h, gate.beta_r, gate.eps_h, gate.eps_r = 0.01, 0.05, 0.4, 0.5
    q_value = {"q": 0.9}
    gate.q_value = lambda features, action: q_value["q"]
    ctx = step(prediction=(0.0, 0.0))
    gate.begin_step(ctx)
    assert gate.query_probability(ctx) == 0.0  # familiar and safe
    q_value["q"] = 0.3
    assert gate.query_probability(ctx) == 1.0  # risky: Q of success below eps_H
    gate.ensemble.members = Members([[1.0, 1.0]])
    gate.begin_step(ctx)
    q_value["q"] = 0.9
    assert gate.query_probability(ctx) == 1.0  # novel: members disagree
    assert gate.hand_back(ctx, np.array([0.1, 0.1]))  # close to the label and Q high
    assert not gate.hand_back(ctx, np.array([0.5, 0.0]))  # 0.25 > beta_R
    q_value["q"] = 0.45
    assert not gate.hand_back(ctx, np.array([0.1, 0.1]))  # Q below eps_R
    gate.on_episode_end(success=False)
    for k in range(20):  # an episode of scores: the thresholds refit to it
        gate.ensemble.step_actions = np.array([[0.0, 0.0], [0.0, k / 10]])
        q_value["q"] = k / 20
        gate.query_probability(ctx)
        gate.end_step(ctx, np.zeros(2), None, 0)
    gate.on_episode_end(success=True)
    doubts = [np.var([0, k / 10]) / 2 for k in range(20)]
    assert gate.beta_h == pytest.approx(np.quantile(doubts, 0.9))
    assert gate.eps_r == pytest.approx(np.median([k / 20 for k in range(20)]))
    assert len(gate.states) == 20 and gate.episode_ends[-1] == 19 and gate.successes[-1] is True


def test_classifier_and_q_training_change_the_weights_and_learn():
    head = MLPHead(2)
    before = [p.detach().clone() for p in head.parameters()]
    trained = trained_classifier()
    assert (
        trained.predict(np.array([[-0.8, 0.0]]))[0] > 0.8 and trained.predict(np.array([[0.8, 0.0]]))[0] < 0.2
    )
    rng = np.random.default_rng(0)
    x = rng.uniform(-1, 1, size=(64, 2)).astype(np.float32)
    train_classifier(head, x, np.ones(64, dtype=np.float32), steps=20, seed=0)
    assert any(not torch.equal(a, b) for a, b in zip(before, head.parameters()))
    # Q: two 10-step episodes with the same actions, one succeeds: Q is higher along it
    features = np.concatenate([np.full((10, 1), 1.0), np.full((10, 1), -1.0)]).astype(np.float32)
    actions = np.zeros((20, 1), dtype=np.float32)
    episode = np.repeat([0, 1], 10)
    ok = _transitions_of(features[:10], actions[:10], actions[:10], episode[:10], success=True)
    bad = _transitions_of(features[10:], actions[10:], actions[10:], episode[10:], success=False)
    data = Transitions(
        **{f: np.concatenate([getattr(ok, f), getattr(bad, f)]) for f in Transitions.__dataclass_fields__}
    )
    q_nets = [MLPHead(2), MLPHead(2)]
    train_q_networks(q_nets, data, steps=1500, seed=0, gamma=0.9)
    q = [min(n.predict(np.array([[s, 0.0]]))[0] for n in q_nets) for s in (1.0, -1.0)]
    assert q[0] > q[1] + 0.2, q  # fixed points: about 0.53 and 0


def test_a_switch_the_robot_asked_for_lasts_until_hand_back_capped_at_max_segment(small_run, tmp_path):
    from lerobot_conformal.dagger.bootstrap import load_policy
    from lerobot_conformal.dagger.episode import EpisodeContext, run_episode
    from lerobot_conformal.dagger.gates import Gate
    from lerobot_conformal.envs.worlds import get_world
    from lerobot_conformal.recording import QuerySource

    class AskOnceNeverHandBack(Gate):
        def query_probability(self, ctx):
            return 1.0 if ctx.step == 0 else 0.0

        def hand_back(self, ctx, label):
            return False

    cfg, _ = small_run
    policy, pre, post = load_policy(cfg.output_dir / "checkpoints" / "initial")
    gate_cfg = ConformalGateConfig(p_h=0.0, handover_steps=2, max_segment=7, tau_scale=None)
    cfg = DaggerConfig(**{**{f: getattr(cfg, f) for f in cfg.__dataclass_fields__}, "gate": gate_cfg})
    world = get_world(cfg.world)
    env = world.make_env(False)
    try:
        result = run_episode(
            EpisodeContext(
                policy, pre, post, world, env, world.make_expert("left"), AskOnceNeverHandBack(gate_cfg), cfg
            ),
            0,
        )
    finally:
        env.close()
    sources = np.array(result.sources)
    assert list(sources[:7]) == [QuerySource.ROBOT] * 7 and (sources[7:] == QuerySource.NONE).all()


def gate_state(out: Path) -> dict:
    """The gate state the run's state.json commits to."""
    saved = json.loads((out / "state.json").read_text())["gate_state"]
    return json.loads((Path(saved) / "gate_state.json").read_text())


def tiny_gate(name: str) -> GateConfig:
    """Each gate with models small enough for a test run."""
    kwargs = {
        "ensemble": {"members": 3, "classifier_steps": 50},
        "thrifty": {"members": 3, "q_steps": 50},
        "safe": {"classifier_steps": 50},
        "lazy": {"classifier_steps": 50},
        "conformal": {"tau": 1.5},
        "never": {"p_h": 0.0},
    }.get(name, {})
    return GateConfig.get_choice_class(name)(**kwargs)


@pytest.mark.parametrize("name", ALL_GATES)
def test_every_gate_runs_end_to_end_and_labels_as_its_rule_says(name, tmp_path, small_config):
    from safetensors.torch import load_file

    from lerobot_conformal.dagger.loop import run_dagger
    from lerobot_conformal.recording import QuerySource

    cfg = small_config(tmp_path / name, gate=tiny_gate(name), eval_episodes=0)
    report = run_dagger(cfg, progress=False)
    assert report["complete"] and report["gate"] == name
    for m in report["rounds"]:
        assert m["ms_per_step"] > 0
        # the deployed policy + 2 members, a new chunk every step; one pass for every other gate
        assert m["forward_passes_per_step"] == pytest.approx(3.0 if name in ("ensemble", "thrifty") else 1.0)
    episodes = [json.loads(line) for line in (cfg.output_dir / "episodes.jsonl").read_text().splitlines()]
    sources = np.concatenate([e["sources"] for e in episodes])
    if name in ("never", "human"):
        assert not (sources == QuerySource.ROBOT).any()  # the robot never asks
    if name == "never":
        assert (sources == QuerySource.NONE).all()
    if name == "always":
        assert (sources == QuerySource.ROBOT).all()
    if name in ("safe", "lazy", "ensemble", "thrifty"):
        models = sorted(p.name for p in (cfg.output_dir / "gate").glob("models_*"))
        assert models == ["models_after_round_00", "models_after_round_01", "models_initial"]
    if name in ("ensemble", "thrifty"):  # members fine-tuned between rounds: their weights moved
        state = gate_state(cfg.output_dir)
        assert all("members_after_round_01" in d for d in state["member_dirs"])
        for k in (1, 2):
            before = load_file(
                cfg.output_dir / "gate" / "members_after_round_00" / f"member_{k}" / "model.safetensors"
            )
            after = load_file(
                cfg.output_dir / "gate" / "members_after_round_01" / f"member_{k}" / "model.safetensors"
            )
            assert any(not torch.equal(before[w], after[w]) for w in before)


@pytest.mark.parametrize("name", ["thrifty", "lazy"])
def test_a_gate_with_trained_models_resumes_as_if_never_stopped(name, tmp_path, monkeypatch, small_config):
    from lerobot_conformal.dagger import loop

    whole = small_config(tmp_path / "whole", gate=tiny_gate(name), eval_episodes=0)
    loop.run_dagger(whole, progress=False)
    cfg = small_config(tmp_path / "run", gate=tiny_gate(name), eval_episodes=0)
    original = loop.run_episode

    def crash_in_episode_one(run, index, round_index=0):
        if index == 1:  # before round 0 ends: the restored memory feeds both refits
            raise KeyboardInterrupt
        return original(run, index, round_index)

    monkeypatch.setattr(loop, "run_episode", crash_in_episode_one)
    with pytest.raises(KeyboardInterrupt):
        loop.run_dagger(cfg, progress=False)
    monkeypatch.setattr(loop, "run_episode", original)
    report = loop.run_dagger(
        small_config(tmp_path / "run", gate=tiny_gate(name), eval_episodes=0, resume=True), progress=False
    )
    assert report["complete"]

    def episodes(out):
        return [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]

    resumed, uninterrupted = episodes(cfg.output_dir), episodes(whole.output_dir)
    assert [e["episode"] for e in resumed] == [0, 1, 2, 3]
    # the restored gate (models, thresholds, memory) decides exactly as the uninterrupted one
    assert [e["sources"] for e in resumed] == [e["sources"] for e in uninterrupted]
    state, reference = gate_state(cfg.output_dir), gate_state(whole.output_dir)
    for key in ("threshold", "beta_h", "beta_r", "eps_h", "eps_r", "tau_safe", "episode_ends", "successes"):
        if key in reference:
            assert state[key] == pytest.approx(reference[key]), key
    # and the models refit from the restored memory are the very same
    for models in ("models_after_round_00", "models_after_round_01"):
        for saved in sorted((whole.output_dir / "gate" / models).glob("*.pt")):
            a = torch.load(saved, weights_only=True)["state_dict"]
            b = torch.load(cfg.output_dir / "gate" / models / saved.name, weights_only=True)["state_dict"]
            assert all(torch.equal(a[k], b[k]) for k in a), (models, saved.name)
