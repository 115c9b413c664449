"""`conformal` as a first-class lerobot policy type: built from scratch by lerobot's own
factory and trainer, with every setting reaching the base policy and its processors."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from lerobot_conformal.policies.conformal.configuration_conformal import ConformalConfig

TINY_BASES = {
    "act": {"dim_model": 32, "n_heads": 2, "dim_feedforward": 64, "n_encoder_layers": 1, "n_decoder_layers": 1,
            "chunk_size": 5, "n_action_steps": 5, "use_vae": False},
    "diffusion": {"down_dims": [16, 32], "horizon": 8, "n_action_steps": 4, "n_groups": 4, "diffusion_step_embed_dim": 16,
                  "num_train_timesteps": 20, "num_inference_steps": 4},
}  # fmt: skip


@pytest.fixture(scope="module")
def reach_demos(tmp_path_factory):
    """A few conformal_reach expert demos (state only), as lerobot-conformal-demos writes them."""
    from lerobot_conformal.demos import DemosConfig, record_demos
    from lerobot_conformal.recording import DatasetTarget

    root = tmp_path_factory.mktemp("reach") / "demos"
    record_demos(
        DemosConfig(world="conformal_reach", episodes=4, dataset=DatasetTarget("test/reach", str(root))),
        progress=False,
    )
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset("test/reach", root=root)


def from_scratch(base_type, dataset, **wrapper):
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    cfg = ConformalConfig(
        base_type=base_type, base_config=dict(TINY_BASES[base_type]), device="cpu", **wrapper
    )
    policy = make_policy(cfg, ds_meta=dataset.meta)
    pre, post = make_pre_post_processors(cfg, dataset_stats=dataset.meta.stats)
    return cfg, policy, pre, post


def training_batch(cfg, dataset_root, size=4):
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    meta = LeRobotDatasetMetadata("test/reach", root=dataset_root)
    dataset = LeRobotDataset(
        "test/reach", root=dataset_root, delta_timestamps=resolve_delta_timestamps(cfg, meta)
    )
    return next(iter(torch.utils.data.DataLoader(dataset, batch_size=size, shuffle=False)))


@pytest.mark.parametrize("base_type", ["act", "diffusion"])
def test_from_scratch_policy_trains_acts_and_steps_the_world(base_type, reach_demos):
    from lerobot_conformal.envs.worlds import get_world
    from lerobot_conformal.recording import observation_frame, policy_batch

    cfg, policy, pre, post = from_scratch(base_type, reach_demos)
    # features reached the base (lerobot's make_policy assigns them after construction)
    assert cfg.base.input_features == cfg.input_features and set(cfg.input_features) == {
        "observation.state", "observation.environment_state"}  # fmt: skip
    assert policy.base.config.output_features == cfg.output_features
    loss, _ = policy.forward(pre(training_batch(cfg, reach_demos.root)))
    assert torch.isfinite(loss)
    loss.backward()
    world = get_world("conformal_reach")
    env = world.make_env(False)
    try:
        obs, _ = world.reset(env, 0)
        policy.eval()
        policy.reset()
        for _ in range(3):
            with torch.no_grad():
                action = post(
                    policy.select_action(pre(policy_batch(observation_frame(world, env, obs, False))))
                )
            assert action.shape == (1, 4) and torch.isfinite(action).all()
            obs, *_ = env.step(action[0].numpy())
        lo, hi = policy.last_interval
        assert lo.shape[-1] == 4 and np.all(lo <= hi)
    finally:
        env.close()


@pytest.mark.parametrize("base_type", ["act", "diffusion"])
def test_processors_are_exactly_the_base_types_own(base_type, reach_demos):
    """The conformal preprocessor normalises as the base type's own would on the same stats,
    and the postprocessor unnormalises the same way."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    cfg, _, pre, post = from_scratch(base_type, reach_demos)
    own_cfg = PreTrainedConfig.get_choice_class(base_type)(**TINY_BASES[base_type], device="cpu")
    make_policy(own_cfg, ds_meta=reach_demos.meta)  # assigns its features, as for ours
    own_pre, own_post = make_pre_post_processors(own_cfg, dataset_stats=reach_demos.meta.stats)
    frame = reach_demos[0]
    observation = {k: frame[k][None] for k in ("observation.state", "observation.environment_state")}
    ours, theirs = pre(dict(observation)), own_pre(dict(observation))
    for key in observation:
        torch.testing.assert_close(ours[key], theirs[key])
    # it did normalise (the state; lerobot's ACT/Diffusion mappings leave ENV features raw)
    assert not torch.equal(ours["observation.state"], observation["observation.state"])
    action = torch.randn(1, 4)
    torch.testing.assert_close(post(action.clone()), own_post(action.clone()))


def test_device_and_normalization_set_after_construction_reach_the_base(reach_demos):
    from lerobot.configs.types import NormalizationMode

    cfg = ConformalConfig(base_type="act", base_config=dict(TINY_BASES["act"]), device="cpu")
    cfg.device = "cuda"  # a string here: no device is needed to see that it is passed on
    cfg.normalization_mapping = {**cfg.normalization_mapping, "ENV": NormalizationMode.MEAN_STD}
    assert cfg.base.device == "cuda"
    assert cfg.base.normalization_mapping["ENV"] == NormalizationMode.MEAN_STD
    cfg.input_features = {}
    assert cfg.base.input_features == {}  # emptied too
    # the base's own settings: changed in base_config, in place or replaced, they are read anew
    cfg.base_config["chunk_size"] = 7
    assert cfg.base.chunk_size == 7
    cfg.base_config = {**TINY_BASES["act"], "dim_model": 48}
    assert cfg.base.dim_model == 48 and cfg.base.chunk_size == TINY_BASES["act"]["chunk_size"]
    # n_obs_steps set on the wrapper reaches a Diffusion base (and its delta indices)
    diffusion = ConformalConfig(
        base_type="diffusion", base_config=dict(TINY_BASES["diffusion"]), n_obs_steps=3, device="cpu"
    )
    assert diffusion.base.n_obs_steps == 3 and len(diffusion.observation_delta_indices) == 3
    assert (
        ConformalConfig(
            base_type="diffusion", base_config=dict(TINY_BASES["diffusion"]), device="cpu"
        ).n_obs_steps
        == 2
    )
    # defaults are ACT's own
    from lerobot.policies.act.configuration_act import ACTConfig

    default = ConformalConfig(base_type="act").base
    assert (default.chunk_size, default.dim_model, default.optimizer_lr) == (
        ACTConfig().chunk_size,
        ACTConfig().dim_model,
        ACTConfig().optimizer_lr,
    )
    assert ConformalConfig(base_type="act").get_optimizer_preset() == ACTConfig().get_optimizer_preset()


def test_multi_key_image_features_reach_the_base(reach_demos):
    """Two cameras and the state, as lerobot's ACT builds them from features."""
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.factory import make_policy_config

    from lerobot_conformal.policies.conformal.modeling_conformal import ConformalPolicy

    features = {
        "observation.state": PolicyFeature(FeatureType.STATE, (4,)),
        "observation.images.front": PolicyFeature(FeatureType.VISUAL, (3, 32, 32)),
        "observation.images.wrist": PolicyFeature(FeatureType.VISUAL, (3, 32, 32)),
    }
    cfg = make_policy_config(
        "conformal",
        base_type="act",
        base_config={**TINY_BASES["act"], "pretrained_backbone_weights": None},
        device="cpu",
    )
    cfg.input_features = features
    cfg.output_features = {"action": PolicyFeature(FeatureType.ACTION, (4,))}
    policy = ConformalPolicy(cfg)
    assert list(policy.base.config.image_features) == ["observation.images.front", "observation.images.wrist"]
    batch = {k: torch.rand(2, *f.shape) for k, f in features.items()}
    assert policy.base.predict_action_chunk(batch).shape == (2, 5, 4)


def test_save_and_load_give_identical_actions(reach_demos, tmp_path):
    from lerobot_conformal.policies.conformal.modeling_conformal import ConformalPolicy

    _, policy, pre, _ = from_scratch("act", reach_demos)
    policy.eval()
    policy.save_pretrained(tmp_path / "ckpt")
    loaded = ConformalPolicy.from_pretrained(tmp_path / "ckpt")
    loaded.eval()
    frame = reach_demos[3]
    batch = pre({k: frame[k][None] for k in ("observation.state", "observation.environment_state")})
    with torch.no_grad():
        torch.testing.assert_close(
            policy.predict_action_chunk(dict(batch)), loaded.predict_action_chunk(dict(batch))
        )
    state = policy.state_dict()
    again = ConformalPolicy(loaded.config)
    again.load_state_dict(state)
    again.eval()
    with torch.no_grad():
        torch.testing.assert_close(
            policy.predict_action_chunk(dict(batch)), again.predict_action_chunk(dict(batch))
        )


def test_the_constructor_annotation_is_the_real_config_class():
    import inspect

    from lerobot_conformal.policies.conformal.modeling_conformal import ConformalPolicy

    annotation = inspect.signature(ConformalPolicy.__init__).parameters["config"].annotation
    assert annotation is ConformalConfig and issubclass(annotation, ConformalConfig)
    assert ConformalPolicy.config_class is ConformalConfig


@pytest.mark.parametrize("base_type", ["act", "diffusion"])
def test_lerobot_train_trains_a_conformal_policy_from_scratch(base_type, reach_demos, tmp_path):
    """lerobot's own CLI, --policy.type=conformal from scratch; the checkpoint then loads and acts."""
    out = tmp_path / "train"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": "egl", "HF_HUB_OFFLINE": "1"}
    command = [
        sys.executable, "-m", "lerobot.scripts.lerobot_train", "--dataset.repo_id=test/reach", f"--dataset.root={reach_demos.root}",
        "--policy.type=conformal", f"--policy.base_type={base_type}", f"--policy.base_config={json.dumps(TINY_BASES[base_type])}",
        "--policy.device=cpu", "--policy.push_to_hub=false", "--steps=3", "--batch_size=4", "--num_workers=0",
        "--save_freq=3", "--log_freq=1", "--env_eval_freq=0", "--dataset.video_backend=pyav", f"--output_dir={out}",
    ]  # fmt: skip
    result = subprocess.run(command, env=env, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    checkpoint = out / "checkpoints" / "last" / "pretrained_model"
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_conformal.policies.conformal.modeling_conformal import ConformalPolicy

    policy = ConformalPolicy.from_pretrained(checkpoint)
    assert (
        policy.config.base_type == base_type
        and policy.config.base.input_features == policy.config.input_features
    )
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
    frame = reach_demos[0]
    with torch.no_grad():
        action = post(
            policy.select_action(
                pre({k: frame[k][None] for k in ("observation.state", "observation.environment_state")})
            )
        )
    assert action.shape == (1, 4) and torch.isfinite(action).all()


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_a_device_set_on_the_wrapper_reaches_base_and_processors(reach_demos):
    cfg, policy, pre, _ = from_scratch("act", reach_demos)
    cfg.device = "cuda"
    policy.to("cuda")
    from lerobot.policies.factory import make_pre_post_processors

    pre, _ = make_pre_post_processors(cfg, dataset_stats=reach_demos.meta.stats)
    frame = reach_demos[0]
    batch = pre({k: frame[k][None] for k in ("observation.state", "observation.environment_state")})
    assert cfg.base.device == "cuda" and batch["observation.state"].device.type == "cuda"
    assert next(policy.base.parameters()).device.type == "cuda"
