"""Entry module for lerobot's plugin discovery, installed as `lerobot_policy_conformal`.

lerobot imports a module named exactly like the distribution; importing it registers our
policy type (`conformal`) and our envs with lerobot's registries. `lerobot_conformal` itself
stays light (its IQT core needs no lerobot), so registration lives here.
"""

import lerobot_conformal  # noqa: F401
import lerobot_conformal.envs.configuration_envs  # noqa: F401  (registers env type "conformal_reach")
import lerobot_conformal.policies.conformal  # noqa: F401  (registers policy type "conformal")
