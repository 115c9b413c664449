"""Fixtures of the policy tests: raw observation streams, and checkpoints loaded bare or
wrapped in a ConformalPolicy. Each fixture is the helper function itself."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from lerobot.configs import PreTrainedConfig
from lerobot.policies.factory import get_policy_class, make_pre_post_processors

from lerobot_conformal.policies.conformal import ConformalConfig, ConformalSettings
from lerobot_conformal.policies.conformal.modeling_conformal import ConformalPolicy, action_stats_of


def _observations(seed: int, steps: int):
    """A deterministic stream of raw observations (what an env would give)."""
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        yield {
            "observation.state": torch.tensor(rng.normal(size=(1, 4)), dtype=torch.float32),
            "observation.environment_state": torch.tensor(
                rng.uniform(-1, 1, size=(1, 3)), dtype=torch.float32
            ),
        }


def _load_bare(checkpoint, **config_overrides):
    config = PreTrainedConfig.from_pretrained(checkpoint)
    for key, value in config_overrides.items():
        setattr(config, key, value)
    return get_policy_class(config.type).from_pretrained(checkpoint, config=config), config


def _wrapped(checkpoint, settings=None, **config_overrides):
    """A ConformalPolicy around the checkpoint (with base config overrides), its processors."""
    bare, config = _load_bare(checkpoint, **config_overrides)
    pre, post = make_pre_post_processors(config, pretrained_path=str(checkpoint))
    conformal_config = ConformalConfig.from_base(config, conformal=settings or ConformalSettings())
    return ConformalPolicy.wrap(bare, conformal_config, dataset_stats=action_stats_of(post)), pre, post


@pytest.fixture
def observations():
    """observations(seed, steps): a deterministic stream of raw observations."""
    return _observations


@pytest.fixture
def load_bare():
    """load_bare(checkpoint, **config_overrides) -> (the base policy, its config)."""
    return _load_bare


@pytest.fixture
def wrapped():
    """wrapped(checkpoint, settings=None, **config_overrides) -> (ConformalPolicy, pre, post)."""
    return _wrapped
