"""The ConformalDAgger deployment loop (docs/dagger.md, docs/method.md), in simulation.

Per control step: the policy's action and interval (ConformalPolicy), the gate's p_r, coin
flips for the robot's query and the human's own intervention p_h, p_t = 1 - (1 - p_r)(1 - p_h).
If labelled, the expert acts (its action is executed and recorded with intervention = true)
and the policy observes the label with p_t; otherwise the policy acts and observes that no
label came. Once the expert takes over it keeps control `gate.handover_steps` steps (labels
with p_t = 1), then hands back and the policy replans.

Between rounds the base policy inside the ConformalPolicy is fine-tuned with lerobot's
trainer on the base demos plus every intervened segment so far, recent rounds weighted more
(--finetune_recency), except the round's held-out episodes; those then re-warm-start the
fine-tuned policy's trackers (--recalibration_every). Gate-off evaluation episodes score the
initial policy and every fine-tuned one (--eval_episodes).

Outputs in output_dir: dataset/ (deployment episodes, LeRobotDataset v3), train_data/ (demos +
interventions), checkpoints/ (one conformal checkpoint per round), episodes.jsonl, state.json,
metrics.json, report.md and report.png. A Ctrl-C drops the episode in progress, finalizes
the datasets and keeps everything up to the last finished episode; --resume=true continues.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import logging
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import torch
from tqdm import tqdm

from lerobot_conformal.dagger.autonomy import AutonomyEvaluator
from lerobot_conformal.dagger.config import DaggerConfig
from lerobot_conformal.dagger.gates import Gate, StepContext, make_gate
from lerobot_conformal.envs.worlds import World, get_world
from lerobot_conformal.recording import DatasetTarget, create_dataset, image_shape_of, make_frame, observation_frame, policy_batch

logger = logging.getLogger(__name__)

SOURCE_NONE, SOURCE_ROBOT, SOURCE_HUMAN = 0, 1, 2


def deployment_features(action_dim: int) -> dict[str, dict]:
    """Per-frame features of deployment episodes, beyond the world's observation/action."""
    vector = {"dtype": "float32", "shape": (action_dim,), "names": None}
    scalar = {"dtype": "float32", "shape": (1,), "names": None}
    flag = {"dtype": "bool", "shape": (1,), "names": None}
    return {
        "intervention": dict(flag),  # as lerobot's dagger strategy names it
        "policy_action": dict(vector),  # what the policy would have done (real units)
        "interval_lo": dict(vector),  # its interval for the executed step
        "interval_hi": dict(vector),
        "uncertainty": dict(scalar),  # u_t
        "query_source": {"dtype": "int64", "shape": (1,), "names": None},  # 0 none, 1 robot, 2 human
        "label_probability": dict(scalar),  # p_t
        "robot_query_probability": dict(scalar),  # p_r
        "covered": dict(flag),  # the expert's action lay in the interval (known at every step in sim)
        "episode_success": dict(flag),
    }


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
            "queries_robot": int((sources == SOURCE_ROBOT).sum()),
            "queries_human": int((sources == SOURCE_HUMAN).sum()),
            "action_error": float(np.mean(self.action_error)),
            "coverage": float(np.mean(np.all(self.group_covered, axis=1))),  # every group at once
            "mean_width": float(np.mean(self.width)),
            "group_coverage": self.group_coverage(),
            "uncertainty": [round(u, 5) for u in self.uncertainty],
            "sources": self.sources,
        }


def run_episode(
    policy, preprocessor, postprocessor, world: World, env, expert, gate: Gate, cfg: DaggerConfig, index: int,
    round_index: int = 0, viz=None,
) -> EpisodeResult:
    """One bounded task attempt under the gate; nothing is written, frames are returned."""
    seed = cfg.seed * 100_003 + index
    expert.strategy = cfg.shift.strategy(index)
    rng = np.random.default_rng([cfg.seed, index])  # the coin flips of this episode
    obs, _ = world.reset(env, seed, cfg.shift.layout_offset_for(index))
    policy.reset()
    p_h = cfg.gate.p_h
    p_floor = policy.config.conformal.p_min
    handover_left, control, was_labelled = 0, SOURCE_NONE, False
    result = EpisodeResult(index, expert.strategy, seed, False, 0, [], [], [], [], [], policy.intervals.group_names)
    info: dict = {}
    for t in range(world.max_steps):
        observation = observation_frame(world, env, obs, cfg.images)
        batch = preprocessor(policy_batch(observation))
        if was_labelled:
            # The expert acted last step: whatever the base had queued was planned before
            # it took over. Plan from the state the expert left, before the robot may act.
            policy.replan()
        with torch.no_grad():
            robot_action = postprocessor(policy.select_action(batch))[0].cpu().numpy().astype(np.float64)
        interval = policy.current_interval()
        lo, hi = interval.lo[0], interval.hi[0]
        u = float(policy.last_uncertainty[0])
        expert_action = np.asarray(expert.act(world.expert_observation(env, obs)), dtype=np.float64)
        ctx = StepContext(t, obs, batch, interval.prediction[0], lo, hi, u, policy)
        robot_coin, human_coin = rng.random(), rng.random()  # drawn every step: reproducible
        if handover_left > 0:
            p_r, p_t, source, handover_left = 1.0, 1.0, control, handover_left - 1
        else:
            p_r = float(gate.query_probability(ctx))
            if not 0.0 <= p_r <= 1.0:
                raise ValueError(f"gate {gate.name!r} returned p_r = {p_r}, outside [0, 1]")
            p_t = 1.0 - (1.0 - p_r) * (1.0 - p_h)
            source = SOURCE_ROBOT if robot_coin < p_r else SOURCE_HUMAN if human_coin < p_h else SOURCE_NONE
            if source != SOURCE_NONE:
                control, handover_left = source, cfg.gate.handover_steps - 1
        labelled = source != SOURCE_NONE
        group_covered = policy.intervals.group_contains(interval, 0, expert_action)
        covered = bool(group_covered.all())
        if labelled:
            executed = expert_action
            policy.observe(expert_action, p_t)
            gate.on_label(ctx, expert_action)
        else:
            executed = robot_action
            policy.observe(None, max(p_t, p_floor))  # a step with no label still counts
        was_labelled = labelled
        result.uncertainty.append(u)
        result.action_error.append(float(np.linalg.norm(robot_action - expert_action)))
        result.group_covered.append(group_covered)
        result.label_probability.append(p_t)
        result.width.append(float(np.mean(hi - lo)))
        result.sources.append(int(source))
        extra = {
            "intervention": np.array([labelled]),
            "policy_action": robot_action.astype(np.float32),
            "interval_lo": lo.astype(np.float32),
            "interval_hi": hi.astype(np.float32),
            "uncertainty": np.array([u], dtype=np.float32),
            "query_source": np.array([source], dtype=np.int64),
            "label_probability": np.array([p_t], dtype=np.float32),
            "robot_query_probability": np.array([p_r], dtype=np.float32),
            "covered": np.array([covered]),
        }
        result.frames.append(make_frame(world, env, obs, executed, cfg.images, extra))
        if viz is not None:
            viz.log_step(
                episode=index, round_index=round_index, step=t,
                effector=world.effector_position(observation["observation.state"]),
                scene=world.scene(observation["observation.environment_state"]), interval=interval,
                uncertainty=u, label=expert_action if labelled else None, source=source, covered=covered,
                images=world.images(obs) if cfg.images else None,
            )  # fmt: skip
        obs, _, terminated, truncated, info = env.step(executed.astype(np.float32))
        if terminated or truncated:
            break
    gate.on_episode_end()
    if viz is not None:
        viz.flush()
    result.success = world.success(info)
    result.steps = len(result.frames)
    for frame in result.frames:
        frame["episode_success"] = np.array([result.success])
    return result


def intervened_segments(frames: list[dict]) -> list[list[dict]]:
    """Consecutive runs of intervened frames (each becomes one training episode, so action
    chunks never span a hand-back)."""
    segments, current = [], []
    for frame in frames:
        if bool(frame["intervention"][0]):
            current.append(frame)
        elif current:
            segments.append(current)
            current = []
    if current:
        segments.append(current)
    return segments


BASE_KEYS = ("action", "task")


def base_frame(frame: dict) -> dict:
    """The frame restricted to the world's base features (what the policy trains on)."""
    return {k: v for k, v in frame.items() if k.startswith("observation.") or k in BASE_KEYS}


class Run:
    """State of one lerobot-conformal-dagger run in its output directory."""

    def __init__(self, cfg: DaggerConfig) -> None:
        self.cfg = cfg
        self.out = cfg.output_dir
        self.world = get_world(cfg.world)
        cfg.shift.validate_strategies(self.world.strategies)
        self.state_path = self.out / "state.json"
        self.episodes_path = self.out / "episodes.jsonl"

    # ------------------------------------------------------------- persistence
    def load_state(self) -> dict:
        return json.loads(self.state_path.read_text())

    def save_state(self, state: dict) -> None:
        tmp = self.state_path.with_suffix(".tmp")
        tmp.write_text(json.dumps(state, indent=2))
        tmp.replace(self.state_path)

    def episode_summaries(self) -> list[dict]:
        if not self.episodes_path.exists():
            return []
        return [json.loads(line) for line in self.episodes_path.read_text().splitlines() if line.strip()]

    def save_policy(self, policy, preprocessor, postprocessor, path: Path) -> Path:
        tmp = path.with_name(path.name + ".tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        policy.save_pretrained(tmp)
        preprocessor.save_pretrained(tmp)
        postprocessor.save_pretrained(tmp)
        shutil.rmtree(path, ignore_errors=True)
        tmp.rename(path)
        return path


def load_policy(path: Path, device: str = "cpu"):
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_conformal.policies.conformal.modeling_conformal import ConformalPolicy

    policy = ConformalPolicy.from_pretrained(path)
    policy.to(device)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(path))
    return policy, pre, post


def _open_dataset(world: World, target: DatasetTarget, images: bool, image_shape, extra: dict | None, resume: bool):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    if resume and target.resolved_root().exists():
        return LeRobotDataset.resume(target.repo_id, root=target.resolved_root())
    return create_dataset(world, target, images, image_shape, extra)


def copy_demos(source_repo_id: str, source_root: Path, episodes: list[int], dataset) -> int:
    """Copy base demos into the training dataset (same features), episode by episode."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    demos = LeRobotDataset(source_repo_id, root=source_root, episodes=episodes, video_backend="pyav")
    keys = [k for k in dataset.features if k.startswith("observation.") or k == "action"]
    current, copied = None, 0
    for i in tqdm(range(len(demos)), desc="copy demos", unit="frame"):
        item = demos[i]
        episode = int(item["episode_index"])
        if current is not None and episode != current:
            dataset.save_episode()
            copied += 1
        current = episode
        frame = {"task": item["task"]}
        for key in keys:
            value = item[key]
            if key.startswith("observation.images."):  # CHW float in [0, 1] -> HWC uint8
                value = (value.permute(1, 2, 0).clamp(0, 1) * 255).round().to(torch.uint8)
            frame[key] = value.numpy()
        dataset.add_frame(frame)
    if current is not None:
        dataset.save_episode()
        copied += 1
    return copied


def prepare_initial_policy(run: Run) -> Path:
    """The conformal checkpoint the run starts from (trained and wrapped here if needed).
    Also sets run.demos = (repo_id, root, episodes) when base demos are available."""
    from lerobot.configs import PreTrainedConfig

    from lerobot_conformal.scripts.wrap import CalibrationSource, PolicyPath, WrapConfig, wrap_checkpoint

    cfg, out = run.cfg, run.out
    initial = out / "checkpoints" / "initial"
    source = cfg.policy
    run.demos = None
    if source.path:
        base = PreTrainedConfig.from_pretrained(source.path)
        if base.type == "conformal":
            shutil.copytree(source.path, initial)
        else:
            wrap_checkpoint(WrapConfig(policy=PolicyPath(source.path), output_dir=initial, conformal=cfg.conformal, device=source.device))
        return initial
    n_train, n_calib = source.demos, source.calibration_demos
    base_config = fresh_base_config(source)
    cache = base_cache_dir(cfg, base_config)
    home = cache if cache is not None else out
    demos_target = DatasetTarget(repo_id=f"{cfg.dataset.repo_id}_demos", root=str(home / "demos"))
    with _cache_lock(cache):
        checkpoint = _cached_or_new_base(cfg, source, base_config, cache, home, demos_target, n_train, n_calib)
    run.demos = (demos_target.repo_id, demos_target.resolved_root(), list(range(n_train)))
    calibration = CalibrationSource()
    if n_calib:
        calibration = CalibrationSource(demos_target.repo_id, str(demos_target.resolved_root()), list(range(n_train, n_train + n_calib)))
    _, _, q0 = wrap_checkpoint(WrapConfig(policy=PolicyPath(str(checkpoint)), output_dir=initial, conformal=cfg.conformal,
                                          calibration=calibration, device=source.device))  # fmt: skip
    if q0 is not None:
        logger.info("split-conformal warm start from %d held-out frames", q0["frames"])
    return initial


def _cached_or_new_base(cfg: DaggerConfig, source, base_config, cache: Path | None, home: Path, demos_target: DatasetTarget,
                        n_train: int, n_calib: int) -> Path:  # fmt: skip
    """The fresh base's checkpoint: from the cache when it has one, else recorded and trained
    (into the cache when there is one)."""
    from lerobot_conformal.scripts.demos import DemosConfig, record_demos
    from lerobot_conformal.training import train_policy

    if cache is not None and (cache / "base").is_dir():
        logger.info("base policy and demos from the cache %s", cache)
        return cache / "base"
    shutil.rmtree(home / "demos", ignore_errors=True)  # a cache entry left half-made
    record_demos(DemosConfig(
        world=cfg.world, strategy=cfg.shift.before, episodes=n_train + n_calib, images=cfg.images,
        seed=10_000_000 + cfg.seed, noise=source.demo_noise, dataset=demos_target,
    ))  # fmt: skip
    checkpoint = train_policy(
        dataset_repo_id=demos_target.repo_id, dataset_root=demos_target.resolved_root(),
        output_dir=_fresh(home / "train_base"), steps=source.train_steps, policy=base_config,
        batch_size=cfg.batch_size, seed=cfg.seed, episodes=list(range(n_train)),
    )  # fmt: skip
    if cache is not None:  # the directory's presence marks the entry complete
        shutil.copytree(checkpoint, cache / "base.tmp", dirs_exist_ok=True)
        (cache / "base.tmp").rename(cache / "base")
        shutil.rmtree(home / "train_base", ignore_errors=True)
        checkpoint = cache / "base"
    return checkpoint


@contextlib.contextmanager
def _cache_lock(cache: Path | None) -> Iterator[None]:
    """Runs sharing a cache entry (a benchmark's workers) build it once: the second waits."""
    if cache is None:
        yield
        return
    with open(cache / ".lock", "w") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def check_threshold_source(cfg: DaggerConfig) -> None:
    """Before anything is written: gate.tau_scale needs a warm start, which a plain ACT or
    Diffusion checkpoint (wrapped here without calibration data) does not have."""
    if cfg.gate.type != "conformal" or cfg.gate.tau_scale is None or not cfg.policy.path:
        return
    config = Path(cfg.policy.path) / "config.json"
    if not config.exists():
        raise FileNotFoundError(f"--policy.path={cfg.policy.path} has no config.json: not a lerobot checkpoint")
    kind = json.loads(config.read_text()).get("type")
    if kind != "conformal":
        raise ValueError(
            f"--policy.path is a {kind!r} checkpoint, wrapped here without calibration data, so it has no warm start "
            "for gate.tau_scale. Wrap it with calibration first (`lerobot-conformal-wrap --policy.path=... "
            "--calibration.repo_id=... --output_dir=...`) and pass that, or set --gate.tau_scale=null --conformal.ask.tau=<width>"
        )


def base_cache_dir(cfg: DaggerConfig, base_config) -> Path | None:
    """Where a fresh base (its demos and trained checkpoint) is cached across runs, keyed by
    everything that determines it (--policy.cache_dir; None: no cache). Runs that differ
    only in the gate, IQT or deployment settings then start from the very same base."""
    if not cfg.policy.cache_dir:
        return None
    import hashlib

    import draccus

    key = {
        "world": cfg.world, "strategy": cfg.shift.before, "images": cfg.images, "seed": cfg.seed,
        "demos": cfg.policy.demos, "calibration_demos": cfg.policy.calibration_demos, "demo_noise": cfg.policy.demo_noise,
        "train_steps": cfg.policy.train_steps, "batch_size": cfg.batch_size, "base": draccus.encode(base_config),
    }  # fmt: skip
    digest = hashlib.sha256(json.dumps(key, sort_keys=True, default=str).encode()).hexdigest()[:16]
    path = Path(cfg.policy.cache_dir) / f"{cfg.world}_{cfg.policy.type}_{digest}"
    path.mkdir(parents=True, exist_ok=True)
    (path / "key.json").write_text(json.dumps(key, indent=2, sort_keys=True, default=str))
    return path


def fresh_base_config(source) -> Any:
    """A small ACT or Diffusion config for training a base on the demos (CPU-friendly).

    Unlike lerobot's defaults, observation.environment_state (feature type ENV) is
    normalised too, as the state is: lerobot's ACT/Diffusion mappings leave it raw, and the
    scene's few-cm variations (goal, pillar) then barely reach the network."""
    if source.type == "act":
        from lerobot.policies.act.configuration_act import ACTConfig

        return _with_env_normalised(ACTConfig(
            chunk_size=source.chunk_size, n_action_steps=source.n_action_steps, dim_model=source.dim_model,
            n_heads=4, dim_feedforward=4 * source.dim_model, n_encoder_layers=2, n_decoder_layers=1,
            use_vae=False, device=source.device, push_to_hub=False,
            # ACT's preset lr (1e-5) is for its 50M-parameter default; this one is ~0.2M.
            optimizer_lr=source.lr, optimizer_lr_backbone=source.lr,
        ))  # fmt: skip
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

    return _with_env_normalised(DiffusionConfig(
        n_obs_steps=2, horizon=source.horizon, n_action_steps=source.n_action_steps, down_dims=(64, 128),
        kernel_size=3, n_groups=8, diffusion_step_embed_dim=64, num_train_timesteps=50, num_inference_steps=10,
        optimizer_lr=source.lr, device=source.device, push_to_hub=False,
    ))  # fmt: skip


def _with_env_normalised(config):
    config.normalization_mapping = {**config.normalization_mapping, "ENV": config.normalization_mapping["STATE"]}
    return config


def run_dagger(cfg: DaggerConfig, progress: bool = True) -> dict:
    """Run (or resume) every round; returns the report dict (also written to metrics.json)."""
    from lerobot_conformal.dagger.report import write_report
    from lerobot_conformal.training import train_policy

    run = Run(cfg)
    out = run.out
    if cfg.resume:
        if not run.state_path.exists():
            raise FileNotFoundError(f"--resume=true but {run.state_path} does not exist: nothing to resume")
        state = run.load_state()
        if state.get("config_world") != cfg.world:
            raise ValueError(f"the run in {out} is for world {state.get('config_world')!r}, not {cfg.world!r}")
        policy, pre, post = load_policy(Path(state["live"]), cfg.policy.device)
    else:
        if out.exists() and any(out.iterdir()):
            raise FileExistsError(f"output_dir {out} exists and is not empty: pass --resume=true or another --output_dir")
        check_threshold_source(cfg)
        out.mkdir(parents=True, exist_ok=True)
        (out / "config.json").write_text(json.dumps(_config_dict(cfg), indent=2, default=str))
        initial = prepare_initial_policy(run)
        policy, pre, post = load_policy(initial, cfg.policy.device)
        if cfg.gate.tau_scale is not None:
            # tau relative to the warm start's u_t (horizon steps from 0), then fixed.
            u0 = policy.intervals.uncertainty_at(0, policy.config.conformal.uncertainty)
            if not u0 > 0:
                raise ValueError(
                    f"gate.tau_scale={cfg.gate.tau_scale} sets tau relative to the warm-started interval width, but "
                    f"the policy has none (u_t = {u0}: no split-conformal calibration). Keep --policy.calibration_demos "
                    "> 0 for a fresh base, wrap a checkpoint with `lerobot-conformal-wrap --calibration.repo_id=...`, "
                    "or give the threshold directly: --gate.tau_scale=null --conformal.ask.tau=<width>"
                )
            policy.config.conformal.ask.tau = float(cfg.gate.tau_scale * u0)
            logger.info("tau = %.4f (gate.tau_scale %.2f x warm-start u_t %.4f)", policy.config.conformal.ask.tau, cfg.gate.tau_scale, u0)
        run.save_policy(policy, pre, post, out / "live")
        state = {"config_world": cfg.world, "next_episode": 0, "tau": policy.config.conformal.ask.tau, "finetuned_rounds": [], "live": str(out / "live"),
                 "demos": [run.demos[0], str(run.demos[1]), run.demos[2]] if run.demos else None, "checkpoints": {}}  # fmt: skip
        run.save_state(state)

    world = run.world
    gate = make_gate(cfg.gate.type, policy.config.conformal.ask)
    env = world.make_env(cfg.images)
    expert = world.make_expert(cfg.shift.before)
    image_shape = image_shape_of(world, env, cfg.images, 0)
    deploy_target = DatasetTarget(
        repo_id=cfg.dataset.repo_id, root=cfg.dataset.root or str(out / "dataset"),
        push_to_hub=cfg.dataset.push_to_hub, private=cfg.dataset.private, tags=cfg.dataset.tags,
    )  # fmt: skip
    train_target = DatasetTarget(repo_id=f"{cfg.dataset.repo_id}_train", root=str(out / "train_data"))
    resume_datasets = cfg.resume
    deploy = _open_dataset(world, deploy_target, cfg.images, image_shape, deployment_features(world.action_dim), resume_datasets)
    train_exists = train_target.resolved_root().exists()
    train = _open_dataset(world, train_target, cfg.images, image_shape, None, resume_datasets)
    if not train_exists and state.get("demos"):
        repo, root, episodes = state["demos"]
        copied = copy_demos(repo, Path(root), episodes, train)
        state["train_rounds"] = [-1] * copied
        run.save_state(state)
    evaluator = AutonomyEvaluator(world, env, cfg.eval_episodes, cfg.seed, cfg.images)
    autonomy = state.setdefault("autonomous", {})

    def evaluate_autonomy(round_index: int, policy, pre, post) -> None:
        """Gate-off episodes of the policy deployed in `round_index` (rounds: the final one)."""
        key = str(round_index)
        if cfg.eval_episodes and key not in autonomy:
            strategy, layout = cfg.regime(round_index)
            autonomy[key] = evaluator.evaluate(policy, pre, post, strategy, layout)
            logger.info("autonomous, policy of round %s: %s", key, autonomy[key])

    viz = None
    if cfg.viz != "none":
        from lerobot_conformal.viz import TubeLogger

        viz = TubeLogger.from_config(cfg, policy, out)
    interrupted = False
    try:
        # The policy deployed next, if its evaluation is missing (a new run, or a crash
        # between a fine-tune and its evaluation): nothing of its round has run yet.
        upcoming = len(state["finetuned_rounds"])
        if state["next_episode"] == upcoming * cfg.episodes_per_round:
            evaluate_autonomy(upcoming, policy, pre, post)
            run.save_state(state)
        for r in range(cfg.rounds):
            if r in state["finetuned_rounds"]:
                continue
            first, stop = r * cfg.episodes_per_round, (r + 1) * cfg.episodes_per_round
            todo = range(max(first, state["next_episode"]), stop)
            bar = tqdm(todo, desc=f"round {r}", unit="ep", disable=not progress)
            for k in bar:
                result = run_episode(policy, pre, post, world, env, expert, gate, cfg, k, r, viz)
                segments = intervened_segments(result.frames)
                frames = result.frames if cfg.record == "all" else [f for s in segments for f in s]
                if frames:
                    for frame in frames:
                        deploy.add_frame(dict(frame))  # add_frame pops keys: keep ours whole
                    deploy.save_episode()
                # Every k-th episode of a round is held out of that round's fine-tune (all its
                # segments), to re-warm-start the trackers for the fine-tuned policy.
                held_out = cfg.recalibration_every > 0 and (k - first) % cfg.recalibration_every == cfg.recalibration_every - 1
                for segment in segments:
                    for frame in segment:
                        train.add_frame(base_frame(frame))
                    train.save_episode()
                    index = train.meta.total_episodes - 1
                    record_train_episode(state, index, r)
                    if held_out:
                        state.setdefault("heldout", {}).setdefault(str(r), []).append(index)
                summary = result.summary(r)
                with run.episodes_path.open("a") as f:
                    f.write(json.dumps(summary) + "\n")
                run.save_policy(policy, pre, post, out / "live")
                state["live"] = str(out / "live")
                state["next_episode"] = k + 1
                run.save_state(state)
                bar.set_postfix(success=summary["success"], labels=summary["labels"], u=f"{np.mean(result.uncertainty):.3f}")
            # Fine-tune between rounds on demos + every intervened segment so far, from the
            # policy as deployed (its IQT state included) to the next round's.
            train.finalize()
            deployed = run.save_policy(policy, pre, post, out / "checkpoints" / f"round_{r:02d}_deployed")
            if cfg.finetune_steps > 0 and train.meta.total_episodes > 0:
                checkpoint = train_policy(
                    dataset_repo_id=train_target.repo_id, dataset_root=train_target.resolved_root(),
                    output_dir=_fresh(out / "train" / f"round_{r:02d}"), steps=cfg.finetune_steps,
                    pretrained_path=deployed, batch_size=cfg.batch_size, seed=cfg.seed + r,
                    episode_weights=finetune_weights(state, train.meta.total_episodes, r, cfg.finetune_recency),
                )  # fmt: skip
                policy, pre, post = load_policy(checkpoint, cfg.policy.device)
                moved = recalibrate_after_finetune(policy, pre, train_target, state.get("heldout", {}).get(str(r), []), r, cfg)
                state.setdefault("recalibrated", {})[str(r)] = moved
            round_checkpoint = run.save_policy(policy, pre, post, out / "checkpoints" / f"round_{r:02d}")
            # The round is done once state.json says so; until then a resume redoes the
            # fine-tune from live/ (the policy as deployed), from then on it deploys this.
            state["checkpoints"][str(r)] = str(round_checkpoint)
            state["finetuned_rounds"].append(r)
            state["live"] = str(round_checkpoint)
            run.save_state(state)
            evaluate_autonomy(r + 1, policy, pre, post)
            run.save_state(state)
            train = _open_dataset(world, train_target, cfg.images, image_shape, None, resume=True)
    except KeyboardInterrupt:
        interrupted = True
        logger.warning("interrupted: the episode in progress was dropped; resume with --resume=true")
        raise
    finally:
        deploy.finalize()
        train.finalize()
        env.close()
        if viz is not None:
            viz.close()
        report = write_report(run, cfg, interrupted=interrupted)
    from lerobot_conformal.recording import push

    push(deploy, deploy_target)
    return report


def record_train_episode(state: dict, index: int, round_index: int) -> None:
    """state["train_rounds"][i] = the round training episode i was labelled in (demos: -1),
    by the dataset's own episode index: episodes saved before a crash and not yet in
    state.json count for the round that saves the next one."""
    rounds = state.setdefault("train_rounds", [])
    rounds.extend([round_index] * (index + 1 - len(rounds)))
    rounds[index] = round_index


def finetune_weights(state: dict, episodes: int, current_round: int, recency: float) -> np.ndarray | None:
    """The fine-tune's episode weights: recency_weights, with this round's held-out segments
    at 0 (they calibrate the result); None when every weight is 1 (lerobot's own sampler)."""
    weights = recency_weights(state.get("train_rounds", []), episodes, current_round, recency)
    heldout = [i for i in state.get("heldout", {}).get(str(current_round), []) if i < episodes]
    if not heldout:
        return weights
    weights = np.ones(episodes) if weights is None else weights
    weights[heldout] = 0.0
    return weights


def recalibrate_after_finetune(policy, preprocessor, train_target: DatasetTarget, heldout: list[int], round_index: int,
                               cfg: DaggerConfig) -> bool | None:  # fmt: skip
    """Re-warm-start the trackers of a just fine-tuned policy from its residuals on the round's
    held-out labelled segments (split conformal on fresh data). The quantiles the trackers
    hold were learned on the policy before the fine-tune; without this the robot keeps asking
    for as long as they take to walk down, however much the fine-tune improved it.
    Returns whether the trackers moved (None: nothing was held out)."""
    if not heldout:
        return None
    from lerobot_conformal.calibration import calibration_pairs

    predictions, targets, valid = calibration_pairs(
        policy, preprocessor, train_target.repo_id, str(train_target.resolved_root()), heldout, cfg.batch_size, progress=False
    )
    moved = policy.intervals.recalibrate(predictions, targets, valid, min_count=cfg.recalibration_min_pairs)
    logger.info("round %d: trackers %s from %d held-out frames (fewest pairs at a horizon: %d)", round_index,
                "re-warm-started" if moved else "kept", predictions.shape[0], int(valid.sum(axis=0).min()))  # fmt: skip
    return moved


def recency_weights(train_rounds: list[int], episodes: int, current_round: int, recency: float) -> np.ndarray | None:
    """Sampling weight of every training episode for the fine-tune after `current_round`:
    recency ** age in rounds (demos count as round -1); None when recency = 1 (uniform).

    After an expert shift the demos and early corrections show the old way of doing the task
    and contradict the new labels; weighing by age lets the recent corrections win."""
    if recency == 1.0:
        return None
    rounds = list(train_rounds)[:episodes]
    if len(rounds) < episodes:  # episodes saved but not yet in state.json (an interrupted run)
        logger.warning("%d training episodes have no recorded round; counting them as round %d", episodes - len(rounds), current_round)
        rounds += [current_round] * (episodes - len(rounds))
    age = np.maximum(current_round - np.asarray(rounds, dtype=np.float64), 0.0)
    return np.power(recency, age)


def _fresh(path: Path) -> Path:
    """lerobot's trainer refuses an existing output dir: clear a leftover of an interrupted run."""
    shutil.rmtree(path, ignore_errors=True)
    return path


def _config_dict(cfg: DaggerConfig) -> dict:
    import draccus

    return draccus.encode(cfg)
