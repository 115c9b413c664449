"""Entry module for lerobot's plugin discovery, installed as `lerobot_policy_conformal`.

lerobot imports a module named exactly like the distribution; importing it registers our
policy, env and other config choices with lerobot's registries.
"""

import lerobot_conformal  # noqa: F401  (registration happens on import)
