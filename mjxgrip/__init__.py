"""mjxgrip: design gripper fingers and tune a vision pose estimator together, in simulation."""

__version__ = "0.1.0"
