"""One deployment episode under a gate (docs/dagger.md).

Per control step: the policy's action and interval (ConformalPolicy), the gate's p_r while
the robot holds control, coin flips for the robot's query and the human's own intervention
p_h, p_t = 1 - (1 - p_r)(1 - p_h). If labelled, the expert acts (its action is executed and
recorded with intervention = true) and the policy observes the label with p_t; otherwise the
policy acts and observes that no label came. Once the expert takes over it keeps control at
least `gate.handover_steps` steps; a switch the robot asked for then lasts until the gate's
hand-back rule fires (at most `gate.max_segment` steps), a human's own intervention ends.
After an expert step the policy replans from the state the expert left.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from lerobot_conformal.dagger.config import DaggerConfig
from lerobot_conformal.dagger.gates import Gate, StepContext
from lerobot_conformal.envs.worlds import World
from lerobot_conformal.recording import QuerySource, make_frame, observation_frame, policy_batch


@dataclass
class EpisodeContext:
    """What every episode of a run shares."""

    policy: Any  # the ConformalPolicy (replaced after each fine-tune)
    preprocessor: Any
    postprocessor: Any
    world: World
    env: Any
    expert: Any
    gate: Gate
    cfg: DaggerConfig
    viz: Any = None  # a TubeLogger, or None


@dataclass
class EpisodeResult:
    index: int
    strategy: str
    seed: int
    success: bool
    steps: int
    frames: list[dict] = field(repr=False)
    uncertainty: list[float] = field(repr=False)
    action_error: list[float] = field(repr=False)
    width: list[float] = field(repr=False)
    sources: list[int] = field(repr=False)
    group_names: list[str] = field(default_factory=list, repr=False)
    group_covered: list[np.ndarray] = field(default_factory=list, repr=False)  # per step: (n_groups,) bool
    label_probability: list[float] = field(default_factory=list, repr=False)  # per step: p_t
    forward_passes: int = 0  # policy forward passes, the gate's extra models included
    decision_seconds: float = 0.0  # time in the policy, its intervals and the gate

    def group_coverage(self) -> dict[str, dict[str, float]]:
        """Per score group, the sums a round's coverage figures are made of: all-step hits
        (the truth, known in simulation), hits among labelled steps, and sum of misses / p_t
        over labelled steps (its mean over all steps estimates all-step miscoverage without
        bias: what a real robot can report)."""
        covered = np.array(self.group_covered, dtype=bool).reshape(len(self.sources), len(self.group_names))
        labelled = np.array(self.sources) > 0
        p = np.array(self.label_probability, dtype=np.float64)
        return {
            name: {
                "hits": int(covered[:, k].sum()),
                "labelled_hits": int(covered[labelled, k].sum()),
                "weighted_misses": float(np.sum(~covered[labelled, k] / p[labelled])),
            }
            for k, name in enumerate(self.group_names)
        }

    def summary(self, round_index: int) -> dict[str, Any]:
        sources = np.array(self.sources)
        return {
            "episode": self.index,
            "round": round_index,
            "strategy": self.strategy,
            "seed": self.seed,
            "success": self.success,
            "steps": self.steps,
            "labels": int((sources > 0).sum()),
            "queries_robot": int((sources == QuerySource.ROBOT).sum()),
            "queries_human": int((sources == QuerySource.HUMAN).sum()),
            "action_error": float(np.mean(self.action_error)),
            "coverage": float(np.mean(np.all(self.group_covered, axis=1))),  # every group at once
            "mean_width": float(np.mean(self.width)),
            "group_coverage": self.group_coverage(),
            "forward_passes": self.forward_passes,
            "decision_seconds": round(self.decision_seconds, 6),
            "uncertainty": [round(u, 5) for u in self.uncertainty],
            "sources": self.sources,
        }


def run_episode(run: EpisodeContext, index: int, round_index: int = 0) -> EpisodeResult:
    """One bounded task attempt under the gate; nothing is written, frames are returned."""
    policy, pre, post, world, env, expert, gate, cfg = (
        run.policy, run.preprocessor, run.postprocessor, run.world, run.env, run.expert, run.gate, run.cfg
    )  # fmt: skip
    seed = cfg.seed * 100_003 + index
    expert.strategy = cfg.shift.strategy(index)
    rng = np.random.default_rng([cfg.seed, index])  # the coin flips of this episode
    # Diffusion samples from torch's global RNG: seeded per episode, an episode decides the same
    # whatever ran before it in this process (a resumed run equals an uninterrupted one).
    torch.manual_seed(int(np.random.default_rng([cfg.seed, index, 1]).integers(2**62)))
    obs, _ = world.reset(env, seed, cfg.shift.layout_offset_for(index))
    policy.reset()
    gate.replan()
    p_h = cfg.gate.p_h
    p_floor = policy.config.conformal.p_min
    control, segment, was_labelled = QuerySource.NONE, 0, False
    result = EpisodeResult(
        index, expert.strategy, seed, False, 0, [], [], [], [], [], policy.intervals.group_names
    )
    chunks_before, extra_before = policy.chunks_predicted, gate.extra_forward_passes
    info: dict = {}
    for t in range(world.max_steps):
        observation = observation_frame(world, env, obs, cfg.images)
        raw = policy_batch(observation)
        started = time.perf_counter()
        batch = pre(raw)
        if was_labelled:
            # The expert acted last step: whatever the base had queued was planned before
            # it took over. Plan from the state the expert left, before the robot may act.
            policy.replan()
            gate.replan()
        with torch.no_grad():
            robot_action = post(policy.select_action(batch))[0].cpu().numpy().astype(np.float64)
        interval = policy.last_chunk_interval()
        lo, hi = interval.lo[0], interval.hi[0]
        u = float(policy.last_uncertainty[0])
        step = StepContext(t, raw, batch, interval.prediction[0], lo, hi, u, policy)
        gate.begin_step(step)
        robot_coin, human_coin = rng.random(), rng.random()  # drawn every step: reproducible
        if control == QuerySource.NONE:
            p_r = float(gate.query_probability(step))
            if not 0.0 <= p_r <= 1.0:
                raise ValueError(f"gate {gate.name!r} returned p_r = {p_r}, outside [0, 1]")
            p_t = 1.0 - (1.0 - p_r) * (1.0 - p_h)
            source = (
                QuerySource.ROBOT
                if robot_coin < p_r
                else QuerySource.HUMAN
                if human_coin < p_h
                else QuerySource.NONE
            )
            control, segment = source, 0
        else:
            p_r, p_t, source = 1.0, 1.0, control  # the expert holds control: a certain label
        result.decision_seconds += time.perf_counter() - started
        expert_action = np.asarray(expert.act(world.expert_observation(env, obs)), dtype=np.float64)
        labelled = source != QuerySource.NONE
        started = time.perf_counter()
        if labelled:
            executed = expert_action
            covered_groups = policy.observe(expert_action, p_t)["group_covered"]
            segment += 1
            if segment >= cfg.gate.handover_steps and (
                control == QuerySource.HUMAN
                or segment >= cfg.gate.max_segment
                or gate.hand_back(step, expert_action)
            ):
                control = QuerySource.NONE
        else:
            executed = robot_action
            policy.observe(None, max(p_t, p_floor))  # a step with no label still counts
            covered_groups = policy.intervals.group_contains(
                interval, 0, expert_action
            )  # sim truth, not fed back
        gate.end_step(step, executed, expert_action if labelled else None, int(source))
        result.decision_seconds += time.perf_counter() - started
        covered = bool(np.all(covered_groups))
        was_labelled = labelled
        result.uncertainty.append(u)
        result.action_error.append(float(np.linalg.norm(robot_action - expert_action)))
        result.group_covered.append(np.asarray(covered_groups, dtype=bool))
        result.label_probability.append(p_t)
        result.width.append(float(np.mean(hi - lo)))
        result.sources.append(int(source))
        extra = {
            "intervention": np.array([labelled]),
            "policy_action": robot_action.astype(np.float32),
            "interval_lo": lo.astype(np.float32),
            "interval_hi": hi.astype(np.float32),
            "uncertainty": np.array([u], dtype=np.float32),
            "query_source": np.array([int(source)], dtype=np.int64),
            "label_probability": np.array([p_t], dtype=np.float32),
            "robot_query_probability": np.array([p_r], dtype=np.float32),
            "covered": np.array([covered]),
        }
        result.frames.append(make_frame(world, env, obs, executed, cfg.images, extra))
        if run.viz is not None:
            run.viz.log_step(
                episode=index, round_index=round_index, step=t,
                effector=world.effector_position(observation["observation.state"]),
                scene=world.scene(observation["observation.environment_state"]), interval=interval,
                uncertainty=u, label=expert_action if labelled else None, source=int(source), covered=covered,
                images=world.images(obs) if cfg.images else None,
            )  # fmt: skip
        obs, _, terminated, truncated, info = env.step(executed.astype(np.float32))
        if terminated or truncated:
            break
    result.success = world.success(info)
    gate.on_episode_end(result.success)
    if run.viz is not None:
        run.viz.flush()
    result.steps = len(result.frames)
    result.forward_passes = (policy.chunks_predicted - chunks_before) + (
        gate.extra_forward_passes - extra_before
    )
    for frame in result.frames:
        frame["episode_success"] = np.array([result.success])
    return result
