"""The ConformalDAgger round loop (docs/dagger.md, docs/method.md), in simulation.

Each round deploys the policy for `episodes_per_round` episodes under the gate
(episode.run_episode), records every episode into the deployment dataset and its intervened
segments into the training data. Between rounds the base policy inside the ConformalPolicy
is fine-tuned with lerobot's trainer on the base demos plus every intervened segment so far,
recent rounds weighted more (--finetune_recency), except the round's held-out episodes;
those then re-warm-start the fine-tuned policy's trackers (--recalibration_every); then the
gate refits its own models. Gate-off evaluation episodes score the initial policy and every
fine-tuned one (--eval_episodes).

Outputs in output_dir: dataset/ (deployment episodes, LeRobotDataset v3), train_data/ (demos +
interventions), checkpoints/ (one conformal checkpoint per round), gate/ (the gate's models
and state), episodes.jsonl, state.json, metrics.json, report.md and report.png. A Ctrl-C drops
the episode in progress, finalizes the datasets and keeps everything up to the last finished
episode; --resume=true continues.
"""

from __future__ import annotations

import fcntl
import json
import logging
import os
import shutil
from pathlib import Path

import draccus
import numpy as np
from tqdm import tqdm

from lerobot_conformal.calibration import calibration_pairs
from lerobot_conformal.dagger.autonomy import AutonomyEvaluator
from lerobot_conformal.dagger.bootstrap import (
    check_threshold_source,
    fresh,
    load_policy,
    prepare_initial_policy,
)
from lerobot_conformal.dagger.config import DaggerConfig
from lerobot_conformal.dagger.episode import EpisodeContext, run_episode
from lerobot_conformal.dagger.gates import Gate, GateSetup, make_gate
from lerobot_conformal.dagger.report import write_report
from lerobot_conformal.dagger.state import RunState
from lerobot_conformal.envs.worlds import get_world
from lerobot_conformal.recording import (
    DatasetTarget,
    EpisodeJournal,
    base_frame,
    copy_demos,
    dataset_is_intact,
    deployment_features,
    image_shape_of,
    intervened_segments,
    open_dataset,
    push,
    set_aside,
)  # fmt: skip
from lerobot_conformal.training import train_policy

logger = logging.getLogger(__name__)


class Run:
    """One lerobot-conformal-dagger run in its output directory: its paths and files."""

    def __init__(self, cfg: DaggerConfig) -> None:
        self.cfg = cfg
        self.out = cfg.output_dir
        self.world = get_world(cfg.world)
        cfg.shift.validate_strategies(self.world.strategies)
        self.state_path = self.out / "state.json"
        self.episodes_path = self.out / "episodes.jsonl"
        self.gate_dir = self.out / "gate"
        self.journal = EpisodeJournal(self.out / "journal")
        self.deploy_target = DatasetTarget(
            repo_id=cfg.dataset.repo_id, root=cfg.dataset.root or str(self.out / "dataset"),
            push_to_hub=cfg.dataset.push_to_hub, private=cfg.dataset.private, tags=cfg.dataset.tags,
        )  # fmt: skip
        self.train_target = DatasetTarget(
            repo_id=f"{cfg.dataset.repo_id}_train", root=str(self.out / "train_data")
        )

    def load_state(self) -> dict:
        return json.loads(self.state_path.read_text())

    def episode_summaries(self) -> list[dict]:
        if not self.episodes_path.exists():
            return []
        return [json.loads(line) for line in self.episodes_path.read_text().splitlines() if line.strip()]

    def append_episode(self, summary: dict) -> None:
        with self.episodes_path.open("a") as f:
            f.write(json.dumps(summary) + "\n")

    def commit(self, state: RunState, policy, preprocessor, postprocessor, gate: Gate, stamp: str,
               live: Path | None = None) -> None:  # fmt: skip
        """Save the policy (unless `live` is already saved) and the gate under a new `stamp`,
        then state.json, which is the commit: a process killed at any moment leaves
        state.json naming a complete policy and gate state, never a half-written one. Older
        stamps are pruned once state.json no longer names them."""
        if live is None:
            live = self.save_policy(policy, preprocessor, postprocessor, self.out / "live" / stamp)
        gate_state = self.gate_dir / "state" / stamp
        gate.save(gate_state)
        previous = (state.live, state.gate_state)
        state.live, state.gate_state = str(live), str(gate_state)
        os.sync()  # the new policy and gate files on disk before state.json names them
        state.save(self.state_path)
        # Older stamps go; the previous pair stays one more commit (a fallback on disk).
        keep = {str(live), str(gate_state), *(p for p in previous if p)}
        for folder in (self.out / "live", self.gate_dir / "state"):
            for old in folder.glob("*") if folder.exists() else []:
                if str(old) not in keep and not old.name.endswith(".tmp"):
                    shutil.rmtree(old, ignore_errors=True)

    def truncate_episodes(self, next_episode: int) -> None:
        """episodes.jsonl rewritten from the journal with exactly the episodes state.json counts
        (a killed run may have written one more line, or half of one, before its commit)."""
        kept = [self.journal.summary(k) for k in self.journal.indices() if k < next_episode]
        tmp = self.episodes_path.with_suffix(".tmp")
        tmp.write_text("".join(json.dumps(e) + "\n" for e in kept if e is not None))
        tmp.replace(self.episodes_path)

    def save_policy(self, policy, preprocessor, postprocessor, path: Path) -> Path:
        tmp = path.with_name(path.name + ".tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        policy.save_pretrained(tmp)
        preprocessor.save_pretrained(tmp)
        postprocessor.save_pretrained(tmp)
        shutil.rmtree(path, ignore_errors=True)
        tmp.rename(path)
        return path

    def gate_setup(self, state: RunState, policy, preprocessor, round_index: int = -1, base_config=None,
                   cache: Path | None = None, episode_weights=None) -> GateSetup:  # fmt: skip
        cfg = self.cfg
        demos = state.demos
        return GateSetup(
            policy=policy, preprocessor=preprocessor, directory=self.gate_dir, seed=cfg.seed, batch_size=cfg.batch_size,
            finetune_steps=cfg.finetune_steps, device=cfg.policy.device,
            heldout_demos=(demos[0], Path(demos[1]), state.heldout_demos) if demos and state.heldout_demos else None,
            train_demos=(demos[0], Path(demos[1]), demos[2]) if demos else None,
            base_config=base_config, base_train_steps=cfg.policy.train_steps,
            member_cache=cache / "members" if cache is not None else None,  # shared by ensemble and thrifty
            train_data=(self.train_target.repo_id, self.train_target.resolved_root()),
            episode_weights=episode_weights, round_index=round_index,
        )  # fmt: skip


class OutputLock:
    """One run writes an output directory at a time (a file lock beside it, released when the
    process ends, however it ends)."""

    def __init__(self, out: Path) -> None:
        self.path = Path(out).parent / f".{Path(out).name}.lock"
        self.handle = None

    def __enter__(self) -> OutputLock:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.handle = open(self.path, "a+")
        try:
            fcntl.flock(self.handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self.handle.seek(0)
            owner = self.handle.read().strip() or "unknown"
            self.handle.close()
            raise RuntimeError(
                f"another run (pid {owner}) is writing {self.path.parent / self.path.name[1:-5]}; wait for it "
                "or choose another --output_dir"
            ) from None
        self.handle.seek(0)
        self.handle.truncate()
        self.handle.write(str(os.getpid()))
        self.handle.flush()
        return self

    def __exit__(self, *exc) -> None:
        fcntl.flock(self.handle, fcntl.LOCK_UN)
        self.handle.close()


# What a resumed run must share with the run it continues (--rounds may grow, --viz, --resume
# and the dataset's push settings may change).
RESUME_FIXED = ("world", "images", "shift", "policy", "conformal", "gate", "episodes_per_round", "finetune_steps",
                "batch_size", "finetune_recency", "recalibration_every", "recalibration_min_pairs", "eval_episodes",
                "record", "seed")  # fmt: skip


def check_same_run(run: Run) -> None:
    """Refuse a resume whose flags would change what the run already did."""
    saved_path = run.out / "config.json"
    if not saved_path.exists():
        raise ValueError(f"{saved_path} is missing: cannot tell whether --resume=true continues the same run")
    saved = json.loads(saved_path.read_text())
    now = json.loads(json.dumps(draccus.encode(run.cfg), default=str))
    changed = [key for key in RESUME_FIXED if saved.get(key) != now.get(key)]
    if changed:
        detail = "; ".join(f"{k}: {saved.get(k)} -> {now.get(k)}" for k in changed)
        raise ValueError(
            f"--resume=true with other settings than the run in {run.out} ({detail}); resume with the same flags "
            "(see its config.json) or start a new --output_dir"
        )


def start_run(run: Run) -> tuple[RunState, tuple, Gate]:
    """A new run: the initial policy, its gate prepared, state.json written."""
    cfg, out = run.cfg, run.out
    if out.exists() and any(out.iterdir()):
        raise FileExistsError(
            f"output_dir {out} exists and is not empty: pass --resume=true or another --output_dir"
        )
    check_threshold_source(cfg)
    if run.deploy_target.resolved_root().exists():  # before anything is trained or written
        raise FileExistsError(
            f"dataset root {run.deploy_target.resolved_root()} already exists; choose another --dataset.root or remove it"
        )
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(draccus.encode(cfg), indent=2, default=str))
    initial = prepare_initial_policy(cfg, out)
    policy, pre, post = load_policy(initial.checkpoint, cfg.policy.device)
    demos = None
    if initial.demos_repo_id is not None:
        demos = [initial.demos_repo_id, str(initial.demos_root), initial.train_episodes]
    state = RunState(cfg.world, cfg.gate.type, "", demos=demos, heldout_demos=initial.heldout_episodes)
    gate = make_gate(cfg.gate)
    gate.prepare(run.gate_setup(state, policy, pre, base_config=initial.base_config, cache=initial.cache))
    run.commit(state, policy, pre, post, gate, "start")  # the policy with the gate's ask rule written in
    return state, (policy, pre, post), gate


def resume_run(run: Run) -> tuple[RunState, tuple, Gate]:
    cfg = run.cfg
    if not run.state_path.exists():
        if run.out.exists() and any(run.out.iterdir()):
            raise FileNotFoundError(
                f"--resume=true but {run.state_path} does not exist: the run in {run.out} stopped before its first "
                "episode was committed (while preparing its policy or gate). Remove that directory and start again"
            )
        raise FileNotFoundError(f"--resume=true but {run.state_path} does not exist: nothing to resume")
    state = RunState.load(run.state_path)
    check_same_run(run)  # world, gate and every setting that shaped the run so far
    gate = make_gate(cfg.gate)
    gate.load(Path(state.gate_state))
    run.truncate_episodes(state.next_episode)
    return state, load_policy(Path(state.live), cfg.policy.device), gate


def run_dagger(cfg: DaggerConfig, progress: bool = True) -> dict:
    """Run (or resume) every round; returns the report dict (also written to metrics.json)."""
    with OutputLock(cfg.output_dir):
        return _run_dagger(cfg, progress)


def _run_dagger(cfg: DaggerConfig, progress: bool) -> dict:
    run = Run(cfg)
    out = run.out
    state, (policy, pre, post), gate = resume_run(run) if cfg.resume else start_run(run)
    world = run.world
    env = world.make_env(cfg.images)
    expert = world.make_expert(cfg.shift.before)
    image_shape = image_shape_of(world, env, cfg.images, 0)
    deploy, train = open_run_datasets(run, state, image_shape)
    train_target = run.train_target
    evaluator = AutonomyEvaluator(world, env, cfg.eval_episodes, cfg.seed, cfg.images)

    def evaluate_autonomy(round_index: int, policy, pre, post) -> None:
        """Gate-off episodes of the policy deployed in `round_index` (rounds: the final one)."""
        key = str(round_index)
        if cfg.eval_episodes and key not in state.autonomous:
            strategy, layout = cfg.regime(round_index)
            state.autonomous[key] = evaluator.evaluate(policy, pre, post, strategy, layout)
            logger.info("autonomous, policy of round %s: %s", key, state.autonomous[key])
        state.save(run.state_path)

    viz = None
    if cfg.viz != "none":
        from lerobot_conformal.viz import TubeLogger

        viz = TubeLogger.from_config(
            cfg, policy, out, world, gate.threshold if cfg.gate.type == "conformal" else None
        )
    episode = EpisodeContext(policy, pre, post, world, env, expert, gate, cfg, viz)
    interrupted = False
    try:
        # The policy deployed next, if its evaluation is missing (a new run, or a crash
        # between a fine-tune and its evaluation): nothing of its round has run yet.
        upcoming = len(state.finetuned_rounds)
        if state.next_episode == upcoming * cfg.episodes_per_round:
            evaluate_autonomy(upcoming, policy, pre, post)
        for r in range(cfg.rounds):
            if r in state.finetuned_rounds:
                continue
            gate.start_round(r)
            first, stop = r * cfg.episodes_per_round, (r + 1) * cfg.episodes_per_round
            bar = tqdm(
                range(max(first, state.next_episode), stop),
                desc=f"round {r}",
                unit="ep",
                disable=not progress,
            )
            for k in bar:
                result = run_episode(episode, k, r)
                segments = intervened_segments(result.frames)
                frames = result.frames if cfg.record == "all" else [f for s in segments for f in s]
                if frames:
                    for frame in frames:
                        deploy.add_frame(dict(frame))  # add_frame pops keys: keep ours whole
                    deploy.save_episode()
                # Every k-th episode of a round is held out of that round's fine-tune (all its
                # segments), to re-warm-start the trackers for the fine-tuned policy.
                held_out = (
                    cfg.recalibration_every > 0
                    and (k - first) % cfg.recalibration_every == cfg.recalibration_every - 1
                )
                for segment in segments:
                    for frame in segment:
                        train.add_frame(base_frame(frame))
                    train.save_episode()
                    index = train.meta.total_episodes - 1
                    state.record_train_episode(index, r)
                    if held_out:
                        state.heldout.setdefault(str(r), []).append(index)
                summary = result.summary(r)
                run.journal.write(k, result.frames, summary)  # durable from here on, whatever kills us
                run.append_episode(summary)
                gate.write_rule(episode.policy)
                state.next_episode = k + 1
                run.commit(state, episode.policy, pre, post, gate, f"episode_{k + 1:06d}")
                bar.set_postfix(
                    success=summary["success"],
                    labels=summary["labels"],
                    u=f"{np.mean(result.uncertainty):.3f}",
                )
            # Fine-tune between rounds on demos + every intervened segment so far, from the
            # policy as deployed (its IQT state included) to the next round's.
            train.finalize()
            deployed = run.save_policy(
                episode.policy, pre, post, out / "checkpoints" / f"round_{r:02d}_deployed"
            )
            weights = None
            if cfg.finetune_steps > 0 and train.meta.total_episodes > 0:
                weights = finetune_weights(state, train.meta.total_episodes, r, cfg.finetune_recency)
                checkpoint = train_policy(
                    dataset_repo_id=train_target.repo_id, dataset_root=train_target.resolved_root(),
                    output_dir=fresh(out / "train" / f"round_{r:02d}"), steps=cfg.finetune_steps,
                    pretrained_path=deployed, batch_size=cfg.batch_size, seed=cfg.seed + r, episode_weights=weights,
                )  # fmt: skip
                policy, pre, post = load_policy(checkpoint, cfg.policy.device)
                state.recalibrated[str(r)] = recalibrate_after_finetune(
                    policy, pre, train_target, state.heldout.get(str(r), []), r, cfg
                )
                gate.refit(run.gate_setup(state, policy, pre, round_index=r, episode_weights=weights))
            gate.write_rule(policy)  # the threshold as used (--gate.target_rate: as calibrated)
            round_checkpoint = run.save_policy(policy, pre, post, out / "checkpoints" / f"round_{r:02d}")
            # The round is done once state.json says so; until then a resume redoes the
            # fine-tune from live/ (the policy as deployed), from then on it deploys this.
            state.checkpoints[str(r)] = str(round_checkpoint)
            state.finetuned_rounds.append(r)
            run.commit(state, policy, pre, post, gate, f"after_round_{r:02d}", live=round_checkpoint)
            episode.policy, episode.preprocessor, episode.postprocessor = policy, pre, post
            evaluate_autonomy(r + 1, policy, pre, post)
            train = open_dataset(world, train_target, cfg.images, image_shape, None, resume=True)
    except BaseException as error:  # Ctrl-C or a failure: the report says incomplete
        interrupted = True
        if isinstance(error, KeyboardInterrupt):
            logger.warning("interrupted: the episode in progress was dropped; resume with --resume=true")
        raise
    finally:
        deploy.finalize()
        train.finalize()
        env.close()
        if viz is not None:
            viz.close()
        report = write_report(run, cfg, interrupted=interrupted)
    push(deploy, run.deploy_target, f"Retry with the same command and --resume=true (output_dir {out}).")
    return report


def open_run_datasets(run: Run, state: RunState, image_shape) -> tuple:
    """The deployment and training datasets, as state.json counts them. A new run creates them
    (the training data starts with the base demos); a resumed one keeps each that is intact
    and rebuilds one that is not (a killed process leaves LeRobot's open parquet files without
    footers) from the episode journal, the demos and the same deterministic bookkeeping, after
    setting the broken one aside."""
    cfg, world = run.cfg, run.world
    done = [k for k in run.journal.indices() if k < state.next_episode]
    if len(done) != state.next_episode:
        raise RuntimeError(
            f"the episode journal in {run.journal.directory} has {len(done)} of the {state.next_episode} finished "
            "episodes state.json counts: the run cannot be resumed faithfully; start a new --output_dir"
        )
    # episodes.jsonl was just rewritten from the journal (resume_run): its labels say which
    # episodes left frames in an --record=intervened dataset.
    labels = {e["episode"]: e["labels"] for e in run.episode_summaries()}
    recorded = [k for k in done if cfg.record == "all" or labels[k] > 0]
    deploy_root, train_root = run.deploy_target.resolved_root(), run.train_target.resolved_root()
    extra = deployment_features(world.action_dim)
    if cfg.resume and deploy_root.exists() and dataset_is_intact(deploy_root, len(recorded)):
        deploy = open_dataset(world, run.deploy_target, cfg.images, image_shape, extra, resume=True)
    else:
        if (
            deploy_root.exists() and cfg.resume
        ):  # a new run never moves an existing dataset: create refuses it
            set_aside(deploy_root)
        deploy = open_dataset(world, run.deploy_target, cfg.images, image_shape, extra, resume=False)
        for k in done:
            segments = intervened_segments(frames := run.journal.read(k))
            frames = frames if cfg.record == "all" else [f for s in segments for f in s]
            if frames:
                for frame in frames:
                    deploy.add_frame(dict(frame))
                deploy.save_episode()
    expected_train = len(state.train_rounds)
    if (
        cfg.resume
        and expected_train
        and train_root.exists()
        and dataset_is_intact(train_root, expected_train)
    ):
        return deploy, open_dataset(world, run.train_target, cfg.images, image_shape, None, resume=True)
    if train_root.exists() and cfg.resume:
        set_aside(train_root)
    train = open_dataset(world, run.train_target, cfg.images, image_shape, None, resume=False)
    rounds = []
    if state.demos:
        repo, root, episodes = state.demos
        rounds = [-1] * copy_demos(repo, Path(root), episodes, train)
    for k in done:
        for segment in intervened_segments(run.journal.read(k)):
            for frame in segment:
                train.add_frame(base_frame(frame))
            train.save_episode()
            rounds.append(k // cfg.episodes_per_round)
    if state.train_rounds and rounds != state.train_rounds:
        raise RuntimeError(
            f"rebuilding {train_root} gave other episodes than state.json records: cannot resume"
        )
    state.train_rounds = rounds
    state.save(run.state_path)
    return deploy, train


def recalibrate_after_finetune(policy, preprocessor, train_target: DatasetTarget, heldout: list[int], round_index: int,
                               cfg: DaggerConfig) -> bool | None:  # fmt: skip
    """Re-warm-start the trackers of a just fine-tuned policy from its residuals on the round's
    held-out labelled segments (split conformal on fresh data). The quantiles the trackers
    hold were learned on the policy before the fine-tune; without this the robot keeps asking
    for as long as they take to walk down, however much the fine-tune improved it.
    Returns whether the trackers moved (None: nothing was held out)."""
    if not heldout:
        return None
    predictions, targets, valid = calibration_pairs(
        policy,
        preprocessor,
        train_target.repo_id,
        str(train_target.resolved_root()),
        heldout,
        cfg.batch_size,
        progress=False,
    )
    moved = policy.intervals.recalibrate(predictions, targets, valid, min_count=cfg.recalibration_min_pairs)
    logger.info("round %d: trackers %s from %d held-out frames (fewest pairs at a horizon: %d)", round_index,
                "re-warm-started" if moved else "kept", predictions.shape[0], int(valid.sum(axis=0).min()))  # fmt: skip
    return moved


def finetune_weights(state: RunState, episodes: int, current_round: int, recency: float) -> np.ndarray | None:
    """The fine-tune's episode weights: recency_weights, with this round's held-out segments
    at 0 (they calibrate the result); None when every weight is 1 (lerobot's own sampler)."""
    weights = recency_weights(state.train_rounds, episodes, current_round, recency)
    heldout = [i for i in state.heldout.get(str(current_round), []) if i < episodes]
    if not heldout:
        return weights
    weights = np.ones(episodes) if weights is None else weights
    weights[heldout] = 0.0
    return weights


def recency_weights(
    train_rounds: list[int], episodes: int, current_round: int, recency: float
) -> np.ndarray | None:
    """Sampling weight of every training episode for the fine-tune after `current_round`:
    recency ** age in rounds (demos count as round -1); None when recency = 1 (uniform).

    After an expert shift the demos and early corrections show the old way of doing the task
    and contradict the new labels; weighing by age lets the recent corrections win."""
    if recency == 1.0:
        return None
    rounds = list(train_rounds)[:episodes]
    if len(rounds) < episodes:  # episodes saved but not yet in state.json (an interrupted run)
        logger.warning(
            "%d training episodes have no recorded round; counting them as round %d",
            episodes - len(rounds),
            current_round,
        )
        rounds += [current_round] * (episodes - len(rounds))
    age = np.maximum(current_round - np.asarray(rounds, dtype=np.float64), 0.0)
    return np.power(recency, age)
