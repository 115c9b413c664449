"""The baseline gates with trained models: SafeDAgger, LazyDAgger, EnsembleDAgger, ThriftyDAgger.

Their rules, in our words (docs/dagger.md has the flags and costs):
- safe: a classifier c(o) = P(safe | o) predicts whether the policy's action is close to the
  expert's (||a* - pi(o)||^2 < tau_safe); the robot asks while c(o) < 0.5, and hands back
  once c(o) >= 0.5 at an expert step.
- lazy: switches to the expert as safe does, but hands back only once the measured
  discrepancy at an expert step is small (||a_R - a*||^2 < return_factor x tau_safe):
  hysteresis, so segments are long and switches few.
- ensemble: doubt nu(o) = mean over action dims of the variance across K policies (the
  deployed one and K - 1 members trained like it); asks while nu > chi, or (with its safety
  classifier) while c(o) < 0.5; hands back after the handover.
- thrifty: novelty (nu > beta_H) or risk (Q(o, a_R) < eps_H, Q = a learned probability of
  task success) switches to the expert; it hands back when ||a_R - a*||^2 < beta_R and
  Q(o, a_R) > eps_R. After every episode beta_H, eps_H and eps_R are refit to that episode's
  scores so that each rule switches about alpha_h of the time.

tau_safe = tau_sup x sum_d range_d^2 (the demo actions' range per dim). Every model retrains
after each fine-tune on the held-out demos (with the fine-tuned policy's predictions) plus
every labelled deployment step so far (with the prediction the policy made at the time).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from lerobot_conformal.dagger.gate_models import (
    EnsembleMembers,
    MLPHead,
    Transitions,
    copy_checkpoint,
    dataset_frames,
    load_head,
    save_heads,
    train_classifier,
    train_q_networks,
)  # fmt: skip
from lerobot_conformal.dagger.gates import Gate, GateConfig, GateSetup, StepContext

logger = logging.getLogger(__name__)


# --------------------------------------------------------------------------- configs
@dataclass
class SafetyClassifierConfig(GateConfig):
    tau_sup: float = (
        0.008  # tau_safe = tau_sup x sum_d range_d^2 (about 20 percent of demo states unsafe in SafeDAgger)
    )
    classifier_steps: int = 1000  # Adam steps (batch 256) per (re)training
    needs_demos = True

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.tau_sup > 0:
            raise ValueError(f"gate.tau_sup must be > 0, got {self.tau_sup}")
        if self.classifier_steps < 1:
            raise ValueError(f"gate.classifier_steps must be >= 1, got {self.classifier_steps}")


@GateConfig.register_subclass("safe")
@dataclass
class SafeGateConfig(SafetyClassifierConfig):
    """SafeDAgger: ask while the safety classifier says unsafe."""

    def build(self) -> Gate:
        return SafeGate(self)


@GateConfig.register_subclass("lazy")
@dataclass
class LazyGateConfig(SafetyClassifierConfig):
    """LazyDAgger: the safety classifier to switch, the measured discrepancy to switch back."""

    return_factor: float = 0.25  # hand back when ||a_R - a*||^2 < return_factor x tau_safe

    def build(self) -> Gate:
        return LazyGate(self)


@dataclass
class EnsembleSettings(SafetyClassifierConfig):
    members: int = 5  # K, the deployed policy included (K - 1 extra models, K - 1 extra forward passes)
    # Doubt threshold: given, else this quantile of nu on the held-out demos.
    chi: float | None = None
    novelty_quantile: float = 0.99

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.members < 2:
            raise ValueError(
                f"gate.members must be >= 2 (the deployed policy and at least one more), got {self.members}"
            )
        if not 0 < self.novelty_quantile < 1:
            raise ValueError(f"gate.novelty_quantile must be in (0, 1), got {self.novelty_quantile}")


@GateConfig.register_subclass("ensemble")
@dataclass
class EnsembleGateConfig(EnsembleSettings):
    """EnsembleDAgger: doubt = variance across K policies, plus its safety classifier."""

    safety: bool = True  # also ask while the safety classifier says unsafe

    def build(self) -> Gate:
        return EnsembleGate(self)


@GateConfig.register_subclass("thrifty")
@dataclass
class ThriftyGateConfig(EnsembleSettings):
    """ThriftyDAgger: novelty (ensemble doubt) and risk (Q of success)."""

    alpha_h: float = 0.01  # target share of switches per rule (--gate.target_rate sets it to target_rate / 2)
    eps_h: float = 0.48  # initial risk threshold to switch (Q below it)
    eps_r: float = 0.495  # initial Q needed to hand back
    q_steps: int = 1000  # TD steps per (re)training
    gamma: float = 0.9999

    def __post_init__(self) -> None:
        super().__post_init__()
        if not 0 < self.alpha_h < 0.5:
            raise ValueError(f"gate.alpha_h must be in (0, 0.5), got {self.alpha_h}")
        if self.q_steps < 1:
            raise ValueError(f"gate.q_steps must be >= 1, got {self.q_steps}")

    def build(self) -> Gate:
        return ThriftyGate(self)


# --------------------------------------------------------------------------- gates
class SafeGate(Gate):
    """SafeDAgger; LazyGate changes the hand-back, EnsembleGate adds the doubt."""

    config: SafetyClassifierConfig

    def __init__(self, config: SafetyClassifierConfig) -> None:
        super().__init__(config)
        self.threshold = 0.5  # on P(unsafe)
        self.tau_safe: float | None = None
        self.classifier: MLPHead | None = None
        self.heldout: dict[str, np.ndarray] | None = (
            None  # held-out demo frames (features, actions, predictions)
        )
        # Labelled deployment steps: features, expert action, the policy's prediction then.
        self.labelled: dict[str, list] = {"features": [], "labels": [], "predictions": []}
        self.models_dir: Path | None = None

    # -- models
    def _heldout_frames(self, setup: GateSetup) -> dict[str, np.ndarray]:
        if setup.heldout_demos is None:
            raise ValueError(f"gate.type={self.name} trains on held-out demos: keep --policy.calibration_demos > 0 "
                             "(a fresh base), they are not available with --policy.path")  # fmt: skip
        repo, root, episodes = setup.heldout_demos
        return dataset_frames(setup.policy, setup.preprocessor, repo, root, episodes, setup.batch_size)

    def _fit_classifier(self, setup: GateSetup) -> None:
        frames = self.heldout
        if self.tau_safe is None:
            span = frames["actions"].max(axis=0) - frames["actions"].min(axis=0)
            self.tau_safe = float(self.config.tau_sup * np.sum(span**2))
        x = [frames["features"]]
        err = [np.sum((frames["actions"] - frames["predictions"]) ** 2, axis=1)]
        if self.labelled["features"]:
            x.append(np.asarray(self.labelled["features"], dtype=np.float32))
            err.append(
                np.sum(
                    (np.asarray(self.labelled["labels"]) - np.asarray(self.labelled["predictions"])) ** 2,
                    axis=1,
                )
            )
        x, err = np.concatenate(x), np.concatenate(err)
        safe = (err < self.tau_safe).astype(np.float32)
        self.classifier = MLPHead(x.shape[1])
        loss = train_classifier(
            self.classifier,
            x,
            safe,
            self.config.classifier_steps,
            seed=setup.seed + 17 * (setup.round_index + 2),
        )
        logger.info("%s: safety classifier on %d frames (%.0f%% unsafe, tau_safe %.4f), loss %.3f", self.name, len(x),
                    100 * (1 - safe.mean()), self.tau_safe, loss)  # fmt: skip

    def _save_models(self, setup: GateSetup) -> None:
        self.models_dir = setup.directory / f"models_round_{setup.round_index + 1:02d}"
        save_heads(self._heads(), self.models_dir)
        _save_npz(self.models_dir / "heldout.npz", self.heldout)

    def _heads(self) -> dict[str, MLPHead]:
        return {"classifier": self.classifier}

    def prepare(self, setup: GateSetup) -> None:
        self.heldout = self._heldout_frames(setup)
        self._fit_classifier(setup)
        self._save_models(setup)

    def refit(self, setup: GateSetup) -> None:
        self.heldout = self._heldout_frames(setup)  # predictions of the fine-tuned policy
        self._fit_classifier(setup)
        self._save_models(setup)

    # -- rule
    def unsafe(self, ctx: StepContext) -> float:
        return 1.0 - float(self.classifier.predict(ctx.features)[0])

    def query_probability(self, ctx: StepContext) -> float:
        return 1.0 if self.crosses(self.unsafe(ctx)) else 0.0

    def hand_back(self, ctx: StepContext, label: np.ndarray) -> bool:
        return self.unsafe(ctx) <= self.threshold

    def end_step(self, ctx: StepContext, executed: np.ndarray, label: np.ndarray | None, source: int) -> None:
        if label is not None:
            self.labelled["features"].append(ctx.features.tolist())
            self.labelled["labels"].append(np.asarray(label, dtype=np.float64).tolist())
            self.labelled["predictions"].append(np.asarray(ctx.prediction, dtype=np.float64).tolist())

    # -- persistence: labelled steps in the memory file, held-out frames with the models
    def state(self) -> dict[str, Any]:
        return {
            **super().state(),
            "tau_safe": self.tau_safe,
            "models_dir": None if self.models_dir is None else str(self.models_dir),
        }

    def arrays(self) -> dict[str, np.ndarray]:
        return {
            **super().arrays(),
            **{f"labelled_{k}": np.asarray(v, dtype=np.float64) for k, v in self.labelled.items()},
        }

    def load_state(self, state: dict[str, Any], arrays: dict[str, np.ndarray]) -> None:
        super().load_state(state, arrays)
        self.tau_safe = state["tau_safe"]
        self.labelled = {k: arrays[f"labelled_{k}"].tolist() for k in self.labelled}
        self.models_dir = Path(state["models_dir"])
        self._load_models(self.models_dir)

    def _load_models(self, directory: Path) -> None:
        self.classifier = load_head(directory / "classifier.pt")
        with np.load(directory / "heldout.npz") as saved:
            self.heldout = {k: saved[k] for k in saved.files}


class LazyGate(SafeGate):
    config: LazyGateConfig

    def hand_back(self, ctx: StepContext, label: np.ndarray) -> bool:
        discrepancy = float(np.sum((np.asarray(ctx.prediction) - np.asarray(label)) ** 2))
        return discrepancy < self.config.return_factor * self.tau_safe


class EnsembleGate(SafeGate):
    """EnsembleDAgger; ThriftyGate reuses its members and doubt."""

    config: EnsembleSettings

    def __init__(self, config: EnsembleSettings) -> None:
        super().__init__(config)
        self.threshold = None  # chi, on nu (set in prepare)
        self.members: EnsembleMembers | None = None
        self.member_dirs: list[str] = []
        self.device = "cpu"
        self._step_actions: np.ndarray | None = None  # (K, D) this step

    # -- members
    def _train_initial_members(self, setup: GateSetup) -> list[Path]:
        from lerobot_conformal.training import train_policy

        if setup.base_config is None or setup.train_demos is None:
            raise ValueError(f"gate.type={self.name} trains its ensemble members like the base, from demos: it needs a "
                             "fresh base (no --policy.path)")  # fmt: skip
        repo, root, episodes = setup.train_demos
        total = len(_episode_lengths(repo, root))
        dirs = []
        for k in range(1, self.config.members):
            home = (
                setup.member_cache if setup.member_cache is not None else setup.directory / "members_initial"
            )
            final = home / f"member_{k}"
            if not final.is_dir():
                rng = np.random.default_rng([setup.seed, k])
                weights = np.zeros(total)  # a bootstrap resample of the training demos
                np.add.at(weights, rng.choice(episodes, size=len(episodes), replace=True), 1.0)
                checkpoint = train_policy(
                    dataset_repo_id=repo, dataset_root=root, output_dir=_fresh(home / f"train_member_{k}"),
                    steps=setup.base_train_steps, policy=_copy_config(setup.base_config), batch_size=setup.batch_size,
                    seed=setup.seed + 7919 * k, episode_weights=weights,
                )  # fmt: skip
                copy_checkpoint(checkpoint, final)
                _remove(home / f"train_member_{k}")
            dirs.append(final)
        return dirs

    def _finetune_members(self, setup: GateSetup) -> list[Path]:
        from lerobot_conformal.training import train_policy

        repo, root = setup.train_data
        total = len(_episode_lengths(repo, root))
        base = (
            np.ones(total)
            if setup.episode_weights is None
            else np.asarray(setup.episode_weights, dtype=np.float64)
        )
        dirs = []
        for k, source in enumerate(self.member_dirs, start=1):
            rng = np.random.default_rng([setup.seed, k, setup.round_index])
            weights = base * rng.poisson(1.0, size=total)  # each member its own bootstrap
            if not weights.sum() > 0:
                weights = base
            out = setup.directory / f"members_round_{setup.round_index:02d}"
            checkpoint = train_policy(
                dataset_repo_id=repo, dataset_root=root, output_dir=_fresh(out / f"train_member_{k}"),
                steps=setup.finetune_steps, pretrained_path=source, batch_size=setup.batch_size,
                seed=setup.seed + 7919 * k + setup.round_index, episode_weights=weights,
            )  # fmt: skip
            dirs.append(copy_checkpoint(checkpoint, out / f"member_{k}"))
            _remove(out / f"train_member_{k}")
        return dirs

    def _load_members(self) -> None:
        self.members = EnsembleMembers([Path(d) for d in self.member_dirs], self.device)
        for policy in self.members.policies:
            _count_forward_passes(policy, self)

    def _heldout_doubt(self, setup: GateSetup) -> np.ndarray:
        repo, root, episodes = setup.heldout_demos
        member_actions = self.members.predict_frames(
            repo, root, episodes, setup.policy.config.base, setup.batch_size
        )
        actions = np.concatenate([self.heldout["predictions"][None], member_actions])  # (K, N, D)
        self.heldout["doubt"] = actions.var(axis=0).mean(axis=1)
        self.heldout["mean_action"] = actions.mean(axis=0)
        return self.heldout["doubt"]

    def _set_chi(self, doubt: np.ndarray) -> None:
        if self.config.target_rate is not None:
            return  # set in round 0
        self.threshold = (
            float(self.config.chi)
            if self.config.chi is not None
            else float(np.quantile(doubt, self.config.novelty_quantile))
        )
        logger.info("%s: doubt threshold %.5f", self.name, self.threshold)

    def prepare(self, setup: GateSetup) -> None:
        self.device = setup.device
        self.member_dirs = [str(d) for d in self._train_initial_members(setup)]
        self._load_members()
        self.heldout = self._heldout_frames(setup)
        self._set_chi(self._heldout_doubt(setup))
        self._fit_classifier(setup)
        self._save_models(setup)

    def refit(self, setup: GateSetup) -> None:
        self.member_dirs = [str(d) for d in self._finetune_members(setup)]
        self._load_members()
        self.heldout = self._heldout_frames(setup)
        self._heldout_doubt(setup)  # for the record; chi is kept as prepared
        self._fit_classifier(setup)
        self._save_models(setup)

    # -- rule
    def begin_step(self, ctx: StepContext) -> None:
        self._step_actions = np.concatenate(
            [np.asarray(ctx.prediction, dtype=np.float64)[None], self.members.act(ctx.observation)]
        )

    def replan(self) -> None:
        self.members.reset()

    def doubt(self) -> float:
        return float(self._step_actions.var(axis=0).mean())

    def query_probability(self, ctx: StepContext) -> float:
        doubtful = self.crosses(self.doubt())
        if not doubtful and self.config.safety:
            doubtful = self.unsafe(ctx) > 0.5
        return 1.0 if doubtful else 0.0

    def hand_back(self, ctx: StepContext, label: np.ndarray) -> bool:
        return True  # after the handover steps

    def on_episode_end(self, success: bool) -> None:
        self.members.reset()

    # -- persistence
    def state(self) -> dict[str, Any]:
        return {**super().state(), "member_dirs": self.member_dirs, "device": self.device}

    def load_state(self, state: dict[str, Any], arrays: dict[str, np.ndarray]) -> None:
        self.member_dirs, self.device = state["member_dirs"], state["device"]
        super().load_state(state, arrays)
        self._load_members()


class ThriftyGate(EnsembleGate):
    config: ThriftyGateConfig

    def __init__(self, config: ThriftyGateConfig) -> None:
        super().__init__(config)
        self.alpha_h = config.alpha_h if config.target_rate is None else config.target_rate / 2
        self.beta_h: float | None = None  # novelty threshold (on nu)
        self.beta_r: float | None = None  # hand-back discrepancy
        self.eps_h, self.eps_r = config.eps_h, config.eps_r
        self.q_nets: list[MLPHead] = []
        # This episode's steps (for the transitions and the per-episode refit) and all finished ones.
        self._episode: dict[str, list] = {
            "features": [],
            "actions": [],
            "mean_actions": [],
            "doubt": [],
            "q": [],
        }
        self.transitions: dict[str, list] = {
            k: [] for k in ("features", "actions", "rewards", "next_features", "next_actions", "done")
        }
        self.demo_transitions: Transitions | None = None

    def _demo_transitions(self, setup: GateSetup) -> Transitions:
        repo, root, episodes = setup.train_demos
        frames = dataset_frames(
            setup.policy, setup.preprocessor, repo, root, episodes, setup.batch_size, predict=False
        )
        return _transitions_of(
            frames["features"], frames["actions"], frames["actions"], frames["episode"], success=True
        )

    def _fit_q(self, setup: GateSetup) -> None:
        data = self.demo_transitions
        if self.transitions["features"]:
            own = Transitions(**{k: np.asarray(v) for k, v in self.transitions.items()})
            data = Transitions(
                **{
                    f: np.concatenate([getattr(data, f), getattr(own, f)])
                    for f in Transitions.__dataclass_fields__
                }
            )
        in_dim = data.features.shape[1] + data.actions.shape[1]
        self.q_nets = [MLPHead(in_dim) for _ in range(2)]
        loss = train_q_networks(
            self.q_nets,
            data,
            self.config.q_steps,
            seed=setup.seed + 31 * (setup.round_index + 2),
            gamma=self.config.gamma,
        )
        logger.info("thrifty: Q-networks on %d transitions, TD loss %.4f", len(data.features), loss)

    def _heads(self) -> dict[str, MLPHead]:
        return {**super()._heads(), "q0": self.q_nets[0], "q1": self.q_nets[1]}

    def _save_models(self, setup: GateSetup) -> None:
        super()._save_models(setup)
        _save_npz(self.models_dir / "demo_transitions.npz", _asdict(self.demo_transitions))

    def _load_models(self, directory: Path) -> None:
        super()._load_models(directory)
        self.q_nets = [load_head(directory / "q0.pt"), load_head(directory / "q1.pt")]
        with np.load(directory / "demo_transitions.npz") as saved:
            self.demo_transitions = Transitions(**{k: saved[k] for k in saved.files})

    def prepare(self, setup: GateSetup) -> None:
        self.device = setup.device
        self.member_dirs = [str(d) for d in self._train_initial_members(setup)]
        self._load_members()
        self.heldout = self._heldout_frames(setup)
        doubt = self._heldout_doubt(setup)
        self.beta_h = float(np.quantile(doubt, 1.0 - self.alpha_h))
        self.beta_r = float(
            np.mean(np.sum((self.heldout["mean_action"] - self.heldout["actions"]) ** 2, axis=1))
        )
        self.demo_transitions = self._demo_transitions(setup)
        self._fit_classifier(setup)  # not used by the rule; kept so the models dir is uniform
        self._fit_q(setup)
        self._save_models(setup)
        logger.info("thrifty: beta_H %.5f, beta_R %.5f", self.beta_h, self.beta_r)

    def refit(self, setup: GateSetup) -> None:
        self.member_dirs = [str(d) for d in self._finetune_members(setup)]
        self._load_members()
        self.heldout = self._heldout_frames(setup)
        self._heldout_doubt(setup)
        if self.demo_transitions is None:
            self.demo_transitions = self._demo_transitions(setup)
        self._fit_classifier(setup)
        self._fit_q(setup)
        self._save_models(setup)

    def q_value(self, features: np.ndarray, action: np.ndarray) -> float:
        x = np.concatenate([features, np.asarray(action, dtype=np.float32)])[None]
        return float(min(q.predict(x)[0] for q in self.q_nets))

    def query_probability(self, ctx: StepContext) -> float:
        nu, q = self.doubt(), self.q_value(ctx.features, ctx.prediction)
        self._episode["doubt"].append(nu)
        self._episode["q"].append(q)
        return 1.0 if nu > self.beta_h or q < self.eps_h else 0.0

    def hand_back(self, ctx: StepContext, label: np.ndarray) -> bool:
        discrepancy = float(np.sum((np.asarray(ctx.prediction) - np.asarray(label)) ** 2))
        return discrepancy < self.beta_r and self.q_value(ctx.features, ctx.prediction) > self.eps_r

    def end_step(self, ctx: StepContext, executed: np.ndarray, label: np.ndarray | None, source: int) -> None:
        super().end_step(ctx, executed, label, source)
        self._episode["features"].append(ctx.features.tolist())
        self._episode["actions"].append(np.asarray(executed, dtype=np.float64).tolist())
        self._episode["mean_actions"].append(self._step_actions.mean(axis=0).tolist())

    def on_episode_end(self, success: bool) -> None:
        super().on_episode_end(success)
        ep = self._episode
        if ep["features"]:
            t = _transitions_of(np.asarray(ep["features"]), np.asarray(ep["actions"]), np.asarray(ep["mean_actions"]),
                                np.zeros(len(ep["features"])), success)  # fmt: skip
            for k in self.transitions:
                self.transitions[k].extend(np.asarray(getattr(t, k)).tolist())
        # Refit the thresholds to this episode's robot-control scores (ThriftyDAgger's rule).
        if len(ep["doubt"]) >= 2:
            self.beta_h = float(np.quantile(ep["doubt"], 1.0 - self.alpha_h))
            self.eps_h = float(np.quantile(ep["q"], self.alpha_h))
            self.eps_r = float(np.median(ep["q"]))
        self._episode = {k: [] for k in self._episode}

    def state(self) -> dict[str, Any]:
        return {**super().state(), "alpha_h": self.alpha_h, "beta_h": self.beta_h, "beta_r": self.beta_r,
                "eps_h": self.eps_h, "eps_r": self.eps_r}  # fmt: skip

    def arrays(self) -> dict[str, np.ndarray]:
        return {
            **super().arrays(),
            **{f"transitions_{k}": np.asarray(v) for k, v in self.transitions.items()},
        }

    def load_state(self, state: dict[str, Any], arrays: dict[str, np.ndarray]) -> None:
        super().load_state(state, arrays)
        for key in ("alpha_h", "beta_h", "beta_r", "eps_h", "eps_r"):
            setattr(self, key, state[key])
        self.transitions = {k: arrays[f"transitions_{k}"].tolist() for k in self.transitions}


# --------------------------------------------------------------------------- helpers
def _transitions_of(features: np.ndarray, actions: np.ndarray, next_policy_actions: np.ndarray, episode: np.ndarray,
                    success: bool) -> Transitions:  # fmt: skip
    """Consecutive frames of the same episode -> transitions; the last frame of each episode is
    terminal, rewarded 1 if the episode succeeded."""
    episode = np.asarray(episode)
    last = np.append(episode[1:] != episode[:-1], True)
    following = np.minimum(np.arange(len(features)) + 1, len(features) - 1)
    return Transitions(
        features=np.asarray(features, dtype=np.float32), actions=np.asarray(actions, dtype=np.float32),
        rewards=(last & success).astype(np.float32), next_features=np.asarray(features, dtype=np.float32)[following],
        next_actions=np.asarray(next_policy_actions, dtype=np.float32)[following], done=last,
    )  # fmt: skip


def _asdict(transitions: Transitions) -> dict[str, np.ndarray]:
    return {f: getattr(transitions, f) for f in Transitions.__dataclass_fields__}


def _save_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    tmp = path.with_name(path.name + ".tmp.npz")
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)
    tmp.replace(path)


def _count_forward_passes(policy, gate: Gate) -> None:
    """Count a member's forward passes into the gate's extra_forward_passes."""
    original = policy.predict_action_chunk

    def counted(*args, **kwargs):
        gate.extra_forward_passes += 1
        return original(*args, **kwargs)

    policy.predict_action_chunk = counted


def _episode_lengths(repo_id: str, root: Path) -> list[int]:
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    meta = LeRobotDatasetMetadata(repo_id, root=root)
    return [int(n) for n in meta.episodes["length"]]


def _copy_config(config):
    import copy

    return copy.deepcopy(config)


def _fresh(path: Path) -> Path:
    _remove(path)
    return path


def _remove(path: Path) -> None:
    import shutil

    shutil.rmtree(path, ignore_errors=True)
