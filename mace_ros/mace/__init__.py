"""The MACE tuner: cross-entropy fine-tuning of any model with `sample` and `log_prob`."""

from mace_ros.mace.tuner import MaceTuner, Progress, Scores, TunerConfig, TuneResult

__all__ = ["MaceTuner", "Progress", "Scores", "TunerConfig", "TuneResult"]
