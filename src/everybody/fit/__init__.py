"""Fitting algorithms: SMPLify / Q-step, EFT / P-step, OMR ((n+1)PnQ), and the dataset driver."""

from everybody.fit.objective import LossWeights, Objective, RenderSettings, Targets
from everybody.fit.omr import OMRConfig, omr, parse_schedule
from everybody.fit.pstep import PerSampleRegressor, PStepConfig, p_step
from everybody.fit.qstep import QStepConfig, SMPLifyConfig, Theta, q_step, smplify
from everybody.fit.run import METHODS, FitConfig, build_targets, fit_batch, fit_dataset

__all__ = [
    "LossWeights", "Objective", "RenderSettings", "Targets", "OMRConfig", "omr", "parse_schedule",
    "PerSampleRegressor", "PStepConfig", "p_step", "QStepConfig", "SMPLifyConfig", "Theta", "q_step",
    "smplify", "METHODS", "FitConfig", "build_targets", "fit_batch", "fit_dataset",
]  # fmt: skip
