"""mace_ros: collision-free IK for robot arms with a MACE-tuned autoregressive prior."""

__version__ = "0.1.0"
