"""The first policy of a run: a given checkpoint (wrapped if it is a plain ACT/Diffusion one),
or a fresh base trained on scripted-expert demos and wrapped with a split-conformal warm start
on held-out demos. Fresh bases can be cached across runs (--policy.cache_dir), keyed by what
determines them, so runs that differ only in the gate or the IQT settings share one base."""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import draccus

from lerobot_conformal.dagger.config import DaggerConfig
from lerobot_conformal.dagger.gate_models import directory_lock
from lerobot_conformal.demos import DemosConfig, record_demos
from lerobot_conformal.policies.conformal.wrapping import (
    CalibrationSource,
    PolicyPath,
    WrapConfig,
    wrap_checkpoint,
)
from lerobot_conformal.recording import DatasetTarget
from lerobot_conformal.training import train_policy

logger = logging.getLogger(__name__)


@dataclass
class InitialPolicy:
    """Where the run's first conformal checkpoint is, and the demos behind it (None with
    --policy.path): the base's training episodes and the held-out calibration episodes."""

    checkpoint: Path
    demos_repo_id: str | None = None
    demos_root: Path | None = None
    train_episodes: list[int] | None = None
    heldout_episodes: list[int] | None = None
    base_config: Any = None  # the recipe that trained the fresh base
    cache: Path | None = None


def load_policy(path: Path, device: str = "cpu"):
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_conformal.policies.conformal.modeling_conformal import ConformalPolicy

    policy = ConformalPolicy.from_pretrained(path)
    policy.to(device)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(path))
    return policy, pre, post


def prepare_initial_policy(cfg: DaggerConfig, out: Path) -> InitialPolicy:
    """The conformal checkpoint the run starts from, at out/checkpoints/initial (trained and
    wrapped here if needed)."""
    from lerobot.configs import PreTrainedConfig

    initial = out / "checkpoints" / "initial"
    source = cfg.policy
    if source.path:
        base = PreTrainedConfig.from_pretrained(source.path)
        if base.type == "conformal":
            shutil.copytree(source.path, initial)
        else:
            wrap_checkpoint(
                WrapConfig(
                    policy=PolicyPath(source.path),
                    output_dir=initial,
                    conformal=cfg.conformal,
                    device=source.device,
                )
            )
        return InitialPolicy(initial)
    n_train, n_calib = source.demos, source.calibration_demos
    base_config = fresh_base_config(source)
    cache = base_cache_dir(cfg, base_config)
    home = cache if cache is not None else out
    demos_target = DatasetTarget(repo_id=f"{cfg.dataset.repo_id}_demos", root=str(home / "demos"))
    with _cache_lock(cache):
        checkpoint = _cached_or_new_base(
            cfg, source, base_config, cache, home, demos_target, n_train, n_calib
        )
    heldout = list(range(n_train, n_train + n_calib))
    calibration = CalibrationSource()
    if n_calib:
        calibration = CalibrationSource(demos_target.repo_id, str(demos_target.resolved_root()), heldout)
    _, _, q0 = wrap_checkpoint(WrapConfig(policy=PolicyPath(str(checkpoint)), output_dir=initial, conformal=cfg.conformal,
                                          calibration=calibration, device=source.device))  # fmt: skip
    if q0 is not None:
        logger.info("split-conformal warm start from %d held-out frames", q0["frames"])
    return InitialPolicy(initial, demos_target.repo_id, demos_target.resolved_root(), list(range(n_train)), heldout,
                         base_config, cache)  # fmt: skip


def _cached_or_new_base(cfg: DaggerConfig, source, base_config, cache: Path | None, home: Path, demos_target: DatasetTarget,
                        n_train: int, n_calib: int) -> Path:  # fmt: skip
    """The fresh base's checkpoint: from the cache when it has one, else recorded and trained
    (into the cache when there is one)."""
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
        output_dir=fresh(home / "train_base"), steps=source.train_steps, policy=base_config,
        batch_size=cfg.batch_size, seed=cfg.seed, episodes=list(range(n_train)),
    )  # fmt: skip
    if cache is not None:  # the directory's presence marks the entry complete
        shutil.copytree(checkpoint, cache / "base.tmp", dirs_exist_ok=True)
        (cache / "base.tmp").rename(cache / "base")
        shutil.rmtree(home / "train_base", ignore_errors=True)
        checkpoint = cache / "base"
    return checkpoint


def _cache_lock(cache: Path | None):
    """Runs sharing a cache entry (a benchmark's workers) build it once: the second waits."""
    return contextlib.nullcontext() if cache is None else directory_lock(cache)


def check_threshold_source(cfg: DaggerConfig) -> None:
    """Before anything is written: gate.tau_scale needs a warm start, which a plain ACT or
    Diffusion checkpoint (wrapped here without calibration data) does not have."""
    if cfg.gate.type != "conformal" or not cfg.gate.scales_warm_start or not cfg.policy.path:
        return
    config = Path(cfg.policy.path) / "config.json"
    if not config.exists():
        raise FileNotFoundError(
            f"--policy.path={cfg.policy.path} has no config.json: not a lerobot checkpoint"
        )
    kind = json.loads(config.read_text()).get("type")
    if kind != "conformal":
        raise ValueError(
            f"--policy.path is a {kind!r} checkpoint, wrapped here without calibration data, so it has no warm start "
            "for gate.tau_scale. Wrap it with calibration first (`lerobot-conformal-wrap --policy.path=... "
            "--calibration.repo_id=... --output_dir=...`) and pass that, or give the threshold: --gate.tau=<width>"
        )


def base_cache_dir(cfg: DaggerConfig, base_config) -> Path | None:
    """Where a fresh base (its demos and trained checkpoint) is cached across runs, keyed by
    everything that determines it (--policy.cache_dir; None: no cache). Runs that differ
    only in the gate, IQT or deployment settings then start from the very same base."""
    if not cfg.policy.cache_dir:
        return None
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
    config.normalization_mapping = {
        **config.normalization_mapping,
        "ENV": config.normalization_mapping["STATE"],
    }
    return config


def fresh(path: Path) -> Path:
    """lerobot's trainer refuses an existing output dir: clear a leftover of an interrupted run."""
    shutil.rmtree(path, ignore_errors=True)
    return path
