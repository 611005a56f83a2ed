"""Fitting algorithms: SMPLify / Q-step, EFT / P-step, OMR ((n+1)PnQ), and the dataset driver."""

from everybody.fit.config import METHODS, PRESETS, FitConfig, parse_schedule
from everybody.fit.objective import LossWeights, Objective, RenderSettings, Targets
from everybody.fit.omr import omr
from everybody.fit.pstep import HeadOnlyNetwork, PerSampleRegressor, PStepConfig, p_step
from everybody.fit.qstep import QStepConfig, SMPLifyConfig, q_step, smplify
from everybody.fit.run import fit_batch, fit_dataset
from everybody.fit.targets import build_targets
from everybody.fit.theta import Theta, predict_theta, theta_distance

__all__ = [
    "LossWeights", "Objective", "RenderSettings", "Targets", "omr", "parse_schedule", "HeadOnlyNetwork",
    "PerSampleRegressor", "PStepConfig", "p_step", "QStepConfig", "SMPLifyConfig", "Theta", "predict_theta",
    "theta_distance", "q_step", "smplify", "METHODS", "PRESETS", "FitConfig", "build_targets", "fit_batch",
    "fit_dataset",
]  # fmt: skip
