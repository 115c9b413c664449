"""LeRobot EnvConfig for conformal_reach: `--env.type=conformal_reach` in lerobot-eval."""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_IMAGES, OBS_STATE

from lerobot_conformal.envs import REACH_GYM_ID, REACH_MAX_STEPS


@EnvConfig.register_subclass("conformal_reach")
@dataclass
class ConformalReachEnvConfig(EnvConfig):
    task: str | None = "ConformalReach-v0"
    fps: int = 10
    episode_length: int = REACH_MAX_STEPS
    obs_type: str = "state"  # or "pixels_agent_pos" (adds a 96x96 camera image)
    image_size: int = 96
    features: dict[str, PolicyFeature] = field(
        default_factory=lambda: {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(4,)),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(4,)),
            "environment_state": PolicyFeature(type=FeatureType.ENV, shape=(8,)),
        }
    )
    features_map: dict[str, str] = field(
        default_factory=lambda: {
            ACTION: ACTION,
            "agent_pos": OBS_STATE,
            "environment_state": OBS_ENV_STATE,
            "pixels/overview": f"{OBS_IMAGES}.overview",
        }
    )

    def __post_init__(self) -> None:
        if self.obs_type == "pixels_agent_pos":
            self.features["pixels/overview"] = PolicyFeature(
                type=FeatureType.VISUAL, shape=(self.image_size, self.image_size, 3)
            )

    @property
    def package_name(self) -> str:
        return "lerobot_conformal.envs"

    @property
    def gym_id(self) -> str:
        return REACH_GYM_ID

    @property
    def gym_kwargs(self) -> dict:
        return {
            "obs_type": self.obs_type,
            "image_size": self.image_size,
            "max_episode_steps": self.episode_length,
        }
