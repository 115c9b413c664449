"""lerobot-conformal: ConformalDAgger (IQT-calibrated intervals) for LeRobot policies."""

__version__ = "0.1.0"
