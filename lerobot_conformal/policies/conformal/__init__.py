"""The `conformal` policy type, in lerobot's layout: configuration_, modeling_, processor_."""

from lerobot_conformal.policies.conformal.configuration_conformal import AskRule, ConformalConfig, ConformalSettings

__all__ = ["AskRule", "ConformalConfig", "ConformalSettings"]
