"""MuJoCo worlds with scripted experts that can change their mind.

Importing this package registers the gymnasium id `lerobot_conformal/ConformalReach-v0`.
"""

import gymnasium as gym

REACH_GYM_ID = "lerobot_conformal/ConformalReach-v0"
REACH_MAX_STEPS = 100

if REACH_GYM_ID not in gym.registry:
    gym.register(
        id=REACH_GYM_ID,
        entry_point="lerobot_conformal.envs.reach:ConformalReachEnv",
        max_episode_steps=REACH_MAX_STEPS,
    )
