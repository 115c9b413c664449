"""Processors of the `conformal` policy: exactly the base policy's.

The wrapper changes no input or output: observations are normalised and actions
unnormalised by the base's own pipelines and statistics, so actions (and the intervals,
which the policy converts with the same statistics) are in real units.
"""

from __future__ import annotations

from typing import Any

from lerobot.policies.factory import make_pre_post_processors

from lerobot_conformal.policies.conformal.configuration_conformal import ConformalConfig


def make_conformal_pre_post_processors(
    config: ConformalConfig, dataset_stats: dict[str, Any] | None = None, **kwargs: Any
):
    """The base policy's pre- and post-processors, built from its config and these stats."""
    return make_pre_post_processors(config.base, dataset_stats=dataset_stats, **kwargs)
