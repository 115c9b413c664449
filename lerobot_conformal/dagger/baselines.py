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

tau_safe = tau_sup x sum_d range_d^2 (the held-out demo actions' range per dim). The models
retrain after each fine-tune: the classifier on the held-out demos (the fine-tuned policy's
predictions) plus every labelled deployment step (the prediction the policy made then); the
members like the deployed policy; the Q-networks on the demos and every deployment step, their
features and target actions recomputed with the current preprocessor and ensemble.
"""

from __future__ import annotations

import copy
import logging
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from lerobot_conformal.dagger.gate_models import (
    EnsembleMembers,
    MLPHead,
    StateLog,
    Transitions,
    base_predictions,
    copy_checkpoint,
    dataset_frames,
    directory_lock,
    features_of,
    load_head,
    save_heads,
    seeded,
    train_classifier,
    train_q_networks,
)
from lerobot_conformal.dagger.gates import Gate, GateConfig, GateSetup, StepContext
from lerobot_conformal.training import train_policy

logger = logging.getLogger(__name__)


# --------------------------------------------------------------------------- configs
@dataclass
class SafetyClassifierConfig(GateConfig):
    # tau_safe = tau_sup x sum_d range_d^2 (SafeDAgger's choice: about a fifth of demo states unsafe)
    tau_sup: float = 0.008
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
class MembersConfig(GateConfig):
    members: int = 5  # K, the deployed policy included (K - 1 extra models and forward passes)
    needs_demos = True

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.members < 2:
            raise ValueError(
                f"gate.members must be >= 2 (the deployed policy and one more), got {self.members}"
            )


@GateConfig.register_subclass("ensemble")
@dataclass
class EnsembleGateConfig(SafetyClassifierConfig, MembersConfig):
    """EnsembleDAgger: doubt = variance across K policies, plus its safety classifier."""

    # Doubt threshold: given, else this quantile of nu on the held-out demos.
    chi: float | None = None
    novelty_quantile: float = 0.99
    safety: bool = True  # also ask while the safety classifier says unsafe

    def __post_init__(self) -> None:
        super().__post_init__()
        if not 0 < self.novelty_quantile < 1:
            raise ValueError(f"gate.novelty_quantile must be in (0, 1), got {self.novelty_quantile}")
        if self.chi is not None and self.target_rate is not None:
            raise ValueError("gate.chi and gate.target_rate both set the doubt threshold: give one")

    def build(self) -> Gate:
        return EnsembleGate(self)


@GateConfig.register_subclass("thrifty")
@dataclass
class ThriftyGateConfig(MembersConfig):
    """ThriftyDAgger: novelty (ensemble doubt) and risk (Q of success)."""

    alpha_h: float = 0.01  # target share of switches per rule (--gate.target_rate steers it in round 0)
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


# --------------------------------------------------------------------------- models
class SafetyClassifier:
    """SafeDAgger's classifier and the data it learns from."""

    def __init__(self, config: SafetyClassifierConfig) -> None:
        self.config = config
        self.tau_safe: float | None = None
        self.head: MLPHead | None = None
        # Labelled deployment steps: raw states, expert action, the policy's prediction then.
        self.states = StateLog()
        self.labels: list[np.ndarray] = []
        self.predictions: list[np.ndarray] = []

    def fit(self, setup: GateSetup) -> None:
        repo, root, episodes = setup.heldout_demos
        heldout = dataset_frames(setup.policy, setup.preprocessor, repo, root, episodes, setup.batch_size)
        if self.tau_safe is None:
            span = heldout["actions"].max(axis=0) - heldout["actions"].min(axis=0)
            self.tau_safe = float(self.config.tau_sup * np.sum(span**2))
        x, err = [heldout["features"]], [np.sum((heldout["actions"] - heldout["predictions"]) ** 2, axis=1)]
        if self.labels:
            x.append(features_of(setup.preprocessor, self.states.batch()))
            err.append(np.sum((np.asarray(self.labels) - np.asarray(self.predictions)) ** 2, axis=1))
        x, err = np.concatenate(x), np.concatenate(err)
        safe = (err < self.tau_safe).astype(np.float32)
        with seeded(setup.seed + 17 * (setup.round_index + 2)):
            self.head = MLPHead(x.shape[1])
            loss = train_classifier(self.head, x, safe, self.config.classifier_steps, seed=setup.seed)
        logger.info(
            "safety classifier on %d frames (%.0f%% unsafe, tau_safe %.4f), loss %.3f",
            len(x), 100 * (1 - safe.mean()), self.tau_safe, loss,
        )  # fmt: skip

    def unsafe(self, ctx: StepContext) -> float:
        return 1.0 - float(self.head.predict(ctx.features)[0])

    def remember(self, ctx: StepContext, label: np.ndarray) -> None:
        self.states.append(ctx.observation)
        self.labels.append(np.asarray(label, dtype=np.float64))
        self.predictions.append(np.asarray(ctx.prediction, dtype=np.float64))

    def arrays(self) -> dict[str, np.ndarray]:
        return {
            **self.states.arrays("classifier_state."),
            "classifier_labels": np.asarray(self.labels, dtype=np.float64),
            "classifier_predictions": np.asarray(self.predictions, dtype=np.float64),
        }

    def load(self, state: dict[str, Any], arrays: dict[str, np.ndarray], models: Path) -> None:
        self.tau_safe = state["tau_safe"]
        self.states.load(arrays, "classifier_state.")
        self.labels, self.predictions = (
            list(arrays["classifier_labels"]),
            list(arrays["classifier_predictions"]),
        )
        self.head = load_head(models / "classifier.pt")


class Ensemble:
    """EnsembleDAgger's K - 1 extra members: trained from scratch like the base (own seed,
    bootstrap resample of the demo episodes), fine-tuned between rounds like the deployed
    policy (own bootstrap of the training episodes)."""

    def __init__(self, size: int) -> None:
        self.size = size
        self.dirs: list[str] = []
        self.members: EnsembleMembers | None = None
        self.device = "cpu"
        self.step_actions: np.ndarray | None = None  # (K, D) this step

    def load_members(self) -> None:
        self.members = EnsembleMembers([Path(d) for d in self.dirs], self.device)

    def train_initial(self, setup: GateSetup, gate_name: str) -> None:
        if setup.base_config is None or setup.train_demos is None:
            raise ValueError(
                f"gate.type={gate_name} trains its ensemble members like the base, from demos: it needs a fresh base "
                "(no --policy.path)"
            )
        self.device = setup.device
        repo, root, episodes = setup.train_demos
        total = _episode_count(repo, root)
        home = setup.member_cache if setup.member_cache is not None else setup.directory / "members_initial"
        dirs = []
        with directory_lock(home):  # runs sharing the cache (benchmark workers) train each member once
            for k in range(1, self.size):
                final = home / f"member_{k}"
                if not final.is_dir():
                    rng = np.random.default_rng([setup.seed, k])
                    weights = np.zeros(total)  # a bootstrap resample of the training demos
                    np.add.at(weights, rng.choice(episodes, size=len(episodes), replace=True), 1.0)
                    with seeded(setup.seed + 7919 * k):
                        checkpoint = train_policy(
                            dataset_repo_id=repo, dataset_root=root, output_dir=_fresh(home / f"train_member_{k}"),
                            steps=setup.base_train_steps, policy=copy.deepcopy(setup.base_config),
                            batch_size=setup.batch_size, seed=setup.seed + 7919 * k, episode_weights=weights,
                        )  # fmt: skip
                    copy_checkpoint(checkpoint, final)
                    shutil.rmtree(home / f"train_member_{k}", ignore_errors=True)
                dirs.append(final)
        if home != setup.directory / "members_initial":  # a shared cache: the run keeps its own copies
            dirs = [copy_checkpoint(d, setup.directory / "members_initial" / d.name) for d in dirs]
        self.dirs = [str(d) for d in dirs]
        self.load_members()

    def finetune(self, setup: GateSetup) -> None:
        # (A resume that redoes a round's fine-tune loads the gate state committed before it,
        # so the members start again from the round's deployed ones.)
        repo, root = setup.train_data
        total = _episode_count(repo, root)
        base = (
            np.ones(total)
            if setup.episode_weights is None
            else np.asarray(setup.episode_weights, dtype=np.float64)
        )
        out = setup.directory / f"members_after_round_{setup.round_index:02d}"
        dirs = []
        for k, source in enumerate(self.dirs, start=1):
            rng = np.random.default_rng([setup.seed, k, setup.round_index])
            weights = base * rng.poisson(1.0, size=total)  # each member its own bootstrap
            if not weights.sum() > 0:
                weights = base
            seed = setup.seed + 7919 * k + setup.round_index
            with seeded(seed):
                checkpoint = train_policy(
                    dataset_repo_id=repo, dataset_root=root, output_dir=_fresh(out / f"train_member_{k}"),
                    steps=setup.finetune_steps, pretrained_path=source, batch_size=setup.batch_size, seed=seed,
                    episode_weights=weights,
                )  # fmt: skip
            dirs.append(str(copy_checkpoint(checkpoint, out / f"member_{k}")))
            shutil.rmtree(out / f"train_member_{k}", ignore_errors=True)
        self.dirs = dirs
        self.load_members()

    def actions_on(self, setup: GateSetup, observations: dict) -> np.ndarray:
        """(K, N, D): the deployed policy's and every member's action on raw observations."""
        base = base_predictions(setup.policy, setup.preprocessor, observations)
        return np.concatenate([base[None], self.members.predict(observations)])

    def frames(self, setup: GateSetup, which: tuple[str, Path, list[int]]) -> tuple[dict, np.ndarray]:
        """Dataset frames (features, actions, episode, predictions) and (K, N, D) actions on them."""
        repo, root, episodes = which
        frames = dataset_frames(setup.policy, setup.preprocessor, repo, root, episodes, setup.batch_size)
        members = self.members.predict_frames(
            repo, root, episodes, setup.policy.config.base, setup.batch_size
        )
        return frames, np.concatenate([frames["predictions"][None], members])

    def begin_step(self, ctx: StepContext) -> int:
        """Every member's action for the step; returns the forward passes that took."""
        prediction = np.asarray(ctx.prediction, dtype=np.float64)[None]
        self.step_actions = np.concatenate([prediction, self.members.act(ctx.observation)])
        passes, self.members.forward_passes = self.members.forward_passes, 0
        return passes

    def reset(self) -> None:
        if self.members is not None:
            self.members.reset()

    def doubt(self) -> float:
        return float(self.step_actions.var(axis=0).mean())

    def state(self) -> dict[str, Any]:
        return {"member_dirs": self.dirs, "device": self.device}

    def load(self, state: dict[str, Any]) -> None:
        self.dirs, self.device = state["member_dirs"], state["device"]
        self.load_members()


def doubt_of(actions: np.ndarray) -> np.ndarray:
    """nu per frame from (K, N, D) actions: mean over dims of the variance across members."""
    return actions.var(axis=0).mean(axis=-1)


# --------------------------------------------------------------------------- gates
class ModelGate(Gate):
    """A gate whose models live in `models_dir` (one folder per (re)training)."""

    def __init__(self, config: GateConfig) -> None:
        super().__init__(config)
        self.models_dir: Path | None = None

    def _heads(self) -> dict[str, MLPHead]:
        return {}

    def _save_models(self, setup: GateSetup) -> None:
        # models_after_round_XX: trained after round XX's fine-tune (initial: before round 0)
        name = "initial" if setup.round_index < 0 else f"after_round_{setup.round_index:02d}"
        self.models_dir = setup.directory / f"models_{name}"
        save_heads(self._heads(), self.models_dir)

    def state(self) -> dict[str, Any]:
        return {**super().state(), "models_dir": None if self.models_dir is None else str(self.models_dir)}

    def load_state(self, state: dict[str, Any], arrays: dict[str, np.ndarray]) -> None:
        super().load_state(state, arrays)
        self.models_dir = Path(state["models_dir"])


class SafeGate(ModelGate):
    """SafeDAgger; LazyGate changes the hand-back."""

    config: SafetyClassifierConfig

    def __init__(self, config: SafetyClassifierConfig) -> None:
        super().__init__(config)
        self.threshold = 0.5  # on P(unsafe)
        self.safety = SafetyClassifier(config)

    def _heads(self) -> dict[str, MLPHead]:
        return {"classifier": self.safety.head}

    def prepare(self, setup: GateSetup) -> None:
        self.safety.fit(setup)
        self._save_models(setup)

    def refit(self, setup: GateSetup) -> None:
        self.safety.fit(setup)  # the held-out demos with the fine-tuned policy's predictions
        self._save_models(setup)

    def score(self, ctx: StepContext) -> float:
        return self.safety.unsafe(ctx)

    def query_probability(self, ctx: StepContext) -> float:
        return 1.0 if self.crosses(self.score(ctx)) else 0.0

    def hand_back(self, ctx: StepContext, label: np.ndarray) -> bool:
        return self.score(ctx) <= self.threshold

    def end_step(self, ctx: StepContext, executed: np.ndarray, label: np.ndarray | None, source: int) -> None:
        super().end_step(ctx, executed, label, source)
        if label is not None:
            self.safety.remember(ctx, label)

    def state(self) -> dict[str, Any]:
        return {**super().state(), "tau_safe": self.safety.tau_safe}

    def arrays(self) -> dict[str, np.ndarray]:
        return {**super().arrays(), **self.safety.arrays()}

    def load_state(self, state: dict[str, Any], arrays: dict[str, np.ndarray]) -> None:
        super().load_state(state, arrays)
        self.safety.load(state, arrays, self.models_dir)


class LazyGate(SafeGate):
    config: LazyGateConfig

    def hand_back(self, ctx: StepContext, label: np.ndarray) -> bool:
        discrepancy = float(np.sum((np.asarray(ctx.prediction) - np.asarray(label)) ** 2))
        return discrepancy < self.config.return_factor * self.safety.tau_safe


class EnsembleGate(SafeGate):
    """EnsembleDAgger. Its score is max(nu / chi, P(unsafe) / 0.5) (without the classifier:
    nu / chi): it asks when the score exceeds 1, or with --gate.target_rate the calibrated
    threshold on the same score."""

    config: EnsembleGateConfig

    def __init__(self, config: EnsembleGateConfig) -> None:
        super().__init__(config)
        self.threshold = 1.0
        self.chi: float | None = None
        self.ensemble = Ensemble(config.members)

    def prepare(self, setup: GateSetup) -> None:
        self.ensemble.train_initial(setup, self.name)
        _, actions = self.ensemble.frames(setup, setup.heldout_demos)
        self.chi = (
            float(self.config.chi)
            if self.config.chi is not None
            else float(np.quantile(doubt_of(actions), self.config.novelty_quantile))
        )
        logger.info("ensemble: doubt threshold chi %.5g", self.chi)
        if self.config.safety:
            self.safety.fit(setup)
        self._save_models(setup)

    def refit(self, setup: GateSetup) -> None:
        self.ensemble.finetune(setup)
        if self.config.safety:
            self.safety.fit(setup)
        self._save_models(setup)

    def _heads(self) -> dict[str, MLPHead]:
        return {"classifier": self.safety.head} if self.config.safety else {}

    def begin_step(self, ctx: StepContext) -> None:
        self.extra_forward_passes += self.ensemble.begin_step(ctx)

    def replan(self) -> None:
        self.ensemble.reset()

    def score(self, ctx: StepContext) -> float:
        doubt = self.ensemble.doubt() / max(self.chi, 1e-12)
        return max(doubt, self.safety.unsafe(ctx) / 0.5) if self.config.safety else doubt

    def hand_back(self, ctx: StepContext, label: np.ndarray) -> bool:
        return True  # after the handover steps

    def on_episode_end(self, success: bool) -> None:
        self.replan()

    def state(self) -> dict[str, Any]:
        return {**super().state(), **self.ensemble.state(), "chi": self.chi}

    def load_state(self, state: dict[str, Any], arrays: dict[str, np.ndarray]) -> None:
        ModelGate.load_state(self, state, arrays)
        if self.config.safety:
            self.safety.load(state, arrays, self.models_dir)
        self.chi = state["chi"]
        self.ensemble.load(state)


class ThriftyGate(ModelGate):
    config: ThriftyGateConfig

    def __init__(self, config: ThriftyGateConfig) -> None:
        super().__init__(config)
        self.ensemble = Ensemble(config.members)
        self.alpha_h = config.alpha_h
        self.beta_h: float | None = None  # novelty threshold (on nu)
        self.beta_r: float | None = None  # hand-back discrepancy: the ensemble's training MSE
        self.eps_h, self.eps_r = config.eps_h, config.eps_r
        self.q_nets: list[MLPHead] = []
        # Every deployment step (Q's transitions) and this episode's scores (the refit).
        self.states = StateLog()
        self.actions: list[np.ndarray] = []
        self.episode_ends: list[int] = []  # index of each episode's last step
        self.successes: list[bool] = []
        self._episode_scores: dict[str, list[float]] = {"doubt": [], "q": []}

    # -- models
    def _training_mse(self, setup: GateSetup, which) -> float:
        """beta_R: mean squared error of the ensemble's mean action on its training frames."""
        frames, actions = self.ensemble.frames(setup, which)
        return float(np.mean(np.sum((actions.mean(axis=0) - frames["actions"]) ** 2, axis=1)))

    def _transitions(self, setup: GateSetup) -> Transitions:
        """Demo and deployment transitions with features from the current preprocessor and the
        next action from the current ensemble's mean (ThriftyDAgger's target)."""
        demos, demo_actions = self.ensemble.frames(setup, setup.train_demos)
        parts = [_transitions_of(demos["features"], demos["actions"], demo_actions.mean(axis=0), demos["episode"], np.ones(len(demos["episode"]), dtype=bool))]  # fmt: skip
        if len(self.states):
            observations = self.states.batch()
            features = features_of(setup.preprocessor, observations)
            mean = self.ensemble.actions_on(setup, observations).mean(axis=0)
            episode = np.zeros(len(features), dtype=np.int64)
            success = np.zeros(len(features), dtype=bool)
            start = 0
            for i, (end, ok) in enumerate(zip(self.episode_ends, self.successes)):
                episode[start : end + 1], success[start : end + 1] = i, ok
                start = end + 1
            parts.append(_transitions_of(features, np.asarray(self.actions), mean, episode, success))
        return Transitions(
            **{f: np.concatenate([getattr(p, f) for p in parts]) for f in Transitions.__dataclass_fields__}
        )

    def _fit_q(self, setup: GateSetup) -> None:
        data = self._transitions(setup)
        in_dim = data.features.shape[1] + data.actions.shape[1]
        with seeded(setup.seed + 31 * (setup.round_index + 2)):
            self.q_nets = [MLPHead(in_dim) for _ in range(2)]
            loss = train_q_networks(
                self.q_nets, data, self.config.q_steps, seed=setup.seed, gamma=self.config.gamma
            )
        logger.info("thrifty: Q-networks on %d transitions, TD loss %.4f", len(data.features), loss)

    def _heads(self) -> dict[str, MLPHead]:
        return {"q0": self.q_nets[0], "q1": self.q_nets[1]}

    def prepare(self, setup: GateSetup) -> None:
        self.ensemble.train_initial(setup, self.name)
        _, heldout_actions = self.ensemble.frames(setup, setup.heldout_demos)
        self.beta_h = float(np.quantile(doubt_of(heldout_actions), 1.0 - self.alpha_h))
        self.beta_r = self._training_mse(setup, setup.train_demos)
        self._fit_q(setup)
        self._save_models(setup)
        logger.info("thrifty: beta_H %.5g, beta_R %.5g", self.beta_h, self.beta_r)

    def refit(self, setup: GateSetup) -> None:
        self.ensemble.finetune(setup)
        repo, root = setup.train_data
        self.beta_r = self._training_mse(setup, (repo, root, list(range(_episode_count(repo, root)))))
        self._fit_q(setup)
        self._save_models(setup)

    # -- rule
    def q_value(self, features: np.ndarray, action: np.ndarray) -> float:
        x = np.concatenate([features, np.asarray(action, dtype=np.float32)])[None]
        return float(min(q.predict(x)[0] for q in self.q_nets))

    def begin_step(self, ctx: StepContext) -> None:
        self.extra_forward_passes += self.ensemble.begin_step(ctx)

    def replan(self) -> None:
        self.ensemble.reset()

    def query_probability(self, ctx: StepContext) -> float:
        nu, q = self.ensemble.doubt(), self.q_value(ctx.features, ctx.prediction)
        self._episode_scores["doubt"].append(nu)
        self._episode_scores["q"].append(q)
        return 1.0 if nu > self.beta_h or q < self.eps_h else 0.0

    def hand_back(self, ctx: StepContext, label: np.ndarray) -> bool:
        discrepancy = float(np.sum((np.asarray(ctx.prediction) - np.asarray(label)) ** 2))
        return discrepancy < self.beta_r and self.q_value(ctx.features, ctx.prediction) > self.eps_r

    def end_step(self, ctx: StepContext, executed: np.ndarray, label: np.ndarray | None, source: int) -> None:
        super().end_step(ctx, executed, label, source)
        self.states.append(ctx.observation)
        self.actions.append(np.asarray(executed, dtype=np.float64))

    def on_episode_end(self, success: bool) -> None:
        self.replan()
        if len(self.states) and (not self.episode_ends or self.episode_ends[-1] < len(self.states) - 1):
            self.episode_ends.append(len(self.states) - 1)
            self.successes.append(bool(success))
        # Refit the thresholds to this episode's robot-control scores (ThriftyDAgger's rule).
        scores = self._episode_scores
        if len(scores["doubt"]) >= 2:
            self.beta_h = float(np.quantile(scores["doubt"], 1.0 - self.alpha_h))
            self.eps_h = float(np.quantile(scores["q"], self.alpha_h))
            self.eps_r = float(np.median(scores["q"]))
        self._episode_scores = {"doubt": [], "q": []}

    def steer_rate(self, robot_labelled: bool) -> None:
        """--gate.target_rate: ThriftyDAgger's own knob is alpha_h (its switch rate)."""
        step = 0.05 * ((1.0 if robot_labelled else 0.0) - self.config.target_rate)
        self.alpha_h = float(np.clip(self.alpha_h * np.exp(-step), 1e-4, 0.49))

    # -- persistence
    def state(self) -> dict[str, Any]:
        thresholds = {k: getattr(self, k) for k in ("alpha_h", "beta_h", "beta_r", "eps_h", "eps_r")}
        return {**super().state(), **self.ensemble.state(), **thresholds, "episode_ends": self.episode_ends,
                "successes": self.successes}  # fmt: skip

    def arrays(self) -> dict[str, np.ndarray]:
        return {
            **super().arrays(),
            **self.states.arrays("state."),
            "actions": np.asarray(self.actions, dtype=np.float64),
        }

    def load_state(self, state: dict[str, Any], arrays: dict[str, np.ndarray]) -> None:
        super().load_state(state, arrays)
        for key in ("alpha_h", "beta_h", "beta_r", "eps_h", "eps_r", "episode_ends", "successes"):
            setattr(self, key, state[key])
        self.states.load(arrays, "state.")
        self.actions = list(arrays["actions"])
        self.q_nets = [load_head(self.models_dir / "q0.pt"), load_head(self.models_dir / "q1.pt")]
        self.ensemble.load(state)


# --------------------------------------------------------------------------- helpers
def _transitions_of(features, actions, next_policy_actions, episode, success) -> Transitions:
    """Consecutive frames of the same episode -> transitions; each episode's last frame is
    terminal, rewarded 1 if the episode succeeded (`success` per frame)."""
    episode = np.asarray(episode)
    last = np.append(episode[1:] != episode[:-1], True)
    following = np.minimum(np.arange(len(features)) + 1, len(features) - 1)
    features = np.asarray(features, dtype=np.float32)
    return Transitions(
        features=features, actions=np.asarray(actions, dtype=np.float32),
        rewards=(last & np.asarray(success, dtype=bool)).astype(np.float32), next_features=features[following],
        next_actions=np.asarray(next_policy_actions, dtype=np.float32)[following], done=last,
    )  # fmt: skip


def _episode_count(repo_id: str, root: Path) -> int:
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    return int(LeRobotDatasetMetadata(repo_id, root=root).total_episodes)


def _fresh(path: Path) -> Path:
    shutil.rmtree(path, ignore_errors=True)
    return path
