"""The ConformalDAgger deployment loop and its gates (docs/dagger.md)."""

# The gate registry is complete once the model-based gates are registered.
import lerobot_conformal.dagger.baselines  # noqa: F401
