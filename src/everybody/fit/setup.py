"""What a fit runs with: the body model, its priors and the base network, built from ``FitConfig``.

The fitting core (``Objective``, ``fit_batch``, ``omr``) takes these as objects; this module is
the one place that turns the config's names and paths into them (``fit_dataset`` calls it unless
they are passed in):

* ``body_model="anny"`` (default): Anny on ``loss_topology`` inside the optimisation, reported
  on the full mesh; Anny's pose and shape priors (``everybody.priors``); the shipped proxy
  regressor (or the one passed in).
* ``body_model="smpl"``: the user's SMPL file (``model_path``, ``gender``), one topology (its own
  6890 vertices); pose prior ``pose_prior`` = "l2" (default), "vposer" (``vposer_path``) or
  "gmm" (``gmm_path``) from ``everybody.priors_smpl``; shape prior ||beta||^2; the network is a
  SPIN-layout checkpoint (``checkpoint``) wrapped by ``regressor.spin_adapter.SpinRegressor``
  (RGB crops). The parts are SMPL's skinning-weight parts (``body.smpl``), PVE-T uses its zero
  pose (``rest_vertices``), fits are written with ``body_model`` "smpl/<gender>".
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from everybody import body as bodies
from everybody import regressor as reg
from everybody.body.base import BodyModel
from everybody.fit.config import FitConfig
from everybody.fit.objective import Objective
from everybody.priors import AnnyPosePrior, AnnyShapePrior
from everybody.priors_smpl import BetasPrior, load_smpl_pose_prior
from everybody.regressor.spin_adapter import SpinRegressor, load_spin_regressor
from everybody.regressor.spin_hmr import SpinHMR

BODY_MODELS: tuple[str, ...] = ("anny", "smpl")
POSE_PRIORS: tuple[str, ...] = ("auto", "anny", "l2", "vposer", "gmm")


@dataclass
class FitModels:
    """body: the model inside the optimisation; full: the same on its full topology (written);
    pose_prior / shape_prior: the objective's priors; regressor: the base network (eval mode)."""

    body: BodyModel
    full: BodyModel
    pose_prior: torch.nn.Module
    shape_prior: torch.nn.Module
    regressor: torch.nn.Module


def check_models_config(cfg: FitConfig) -> None:
    """Raise ValueError (naming the setting) for a body model / prior / file choice that cannot work."""
    if cfg.body_model not in BODY_MODELS:
        raise ValueError(f"body_model {cfg.body_model!r}: expected one of {', '.join(BODY_MODELS)}")
    if cfg.pose_prior not in POSE_PRIORS:
        raise ValueError(f"pose_prior {cfg.pose_prior!r}: expected one of {', '.join(POSE_PRIORS)}")
    if cfg.body_model == "anny":
        if cfg.pose_prior not in ("auto", "anny"):
            raise ValueError(f"pose_prior {cfg.pose_prior!r}: SMPL's priors need body_model 'smpl' (Anny uses 'anny')")
        return
    if cfg.model_path is None:
        raise ValueError("body_model 'smpl': needs model_path, the SMPL model file (--model-path SMPL_NEUTRAL.pkl)")
    if cfg.pose_prior == "anny":
        raise ValueError("pose_prior 'anny': Anny's prior does not apply to SMPL (use l2, vposer or gmm)")
    if cfg.pose_prior == "vposer" and cfg.vposer_path is None:
        raise ValueError("pose_prior 'vposer': needs vposer_path (--vposer-path DIR)")
    if cfg.pose_prior == "gmm" and cfg.gmm_path is None:
        raise ValueError("pose_prior 'gmm': needs gmm_path (--gmm-path gmm_08.pkl)")
    if cfg.p_step.trainable != "all" or cfg.p_step.shape_lr_scale != 1.0:
        raise ValueError("body_model 'smpl': the SPIN network's P-step fine-tunes all weights at one lr "
                         "(p_step.trainable='all', shape_lr_scale=1; FitConfig.preset('smpl'))")  # fmt: skip


def load_regressor(cfg: FitConfig, device: str = "cpu") -> torch.nn.Module:
    """The base network the config names: SMPL -> the SPIN-layout ``checkpoint``; Anny -> the shipped
    regressor (or ``checkpoint``, a project regressor checkpoint)."""
    if cfg.body_model == "smpl":
        if cfg.checkpoint is None:
            raise ValueError("body_model 'smpl': needs checkpoint, a SPIN-layout network (--checkpoint SPIN.pt)")
        return load_spin_regressor(cfg.checkpoint, device=device)
    return reg.load(cfg.checkpoint, device=device) if cfg.checkpoint else reg.load_default(device=device)


def load_body_and_priors(cfg: FitConfig, device: str = "cpu") -> tuple[BodyModel, BodyModel, torch.nn.Module,
                                                                       torch.nn.Module]:  # fmt: skip
    """(body, full body, pose prior, shape prior) of ``cfg.body_model`` (module docstring)."""
    check_models_config(cfg)
    if cfg.body_model == "anny":
        body = bodies.load("anny", topology=cfg.loss_topology, device=device)
        return body, body.full(), AnnyPosePrior().to(device), AnnyShapePrior().to(device)
    body = bodies.load("smpl", model_path=cfg.model_path, gender=cfg.gender, device=device)
    kind = "l2" if cfg.pose_prior == "auto" else cfg.pose_prior
    path = cfg.vposer_path if kind == "vposer" else cfg.gmm_path if kind == "gmm" else None
    pose_prior = load_smpl_pose_prior(kind, path).to(device)
    return body, body.full(), pose_prior, BetasPrior(body.num_shape).to(device)


def load_fit_models(cfg: FitConfig, device: str = "cpu", regressor: torch.nn.Module | None = None) -> FitModels:
    """Everything ``cfg`` names, loaded on ``device``; ``regressor`` (if given; a bare ``SpinHMR`` is
    wrapped in ``SpinRegressor``) replaces the config's network."""
    body, full, pose_prior, shape_prior = load_body_and_priors(cfg, device)
    net = as_fit_network(regressor if regressor is not None else load_regressor(cfg, device))
    return FitModels(body, full, pose_prior, shape_prior, net.to(device).eval())


def as_fit_network(net: torch.nn.Module) -> torch.nn.Module:
    """``net`` behind the fitting core's interface: a bare ``SpinHMR`` is wrapped in ``SpinRegressor``."""
    return SpinRegressor(net) if isinstance(net, SpinHMR) else net


def fit_objective(models: FitModels, cfg: FitConfig) -> Objective:
    """The objective of a fit: ``models``' body and priors (injected), ``cfg``'s weights and rendering."""
    return Objective(models.body, cfg.weights, cfg.render, pose_prior=models.pose_prior, shape_prior=models.shape_prior)
