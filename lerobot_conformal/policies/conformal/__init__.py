"""The `conformal` policy type, in lerobot's layout: configuration_, modeling_, processor_."""

from lerobot_conformal.policies.conformal.configuration_conformal import (
    AskRule,
    ConformalConfig,
    ConformalSettings,
)
from lerobot_conformal.policies.conformal.modeling_conformal import ConformalPolicy
from lerobot_conformal.policies.conformal.processor_conformal import make_conformal_pre_post_processors

__all__ = [
    "AskRule",
    "ConformalConfig",
    "ConformalPolicy",
    "ConformalSettings",
    "make_conformal_pre_post_processors",
]
