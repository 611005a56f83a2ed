"""Adult Anny body shapes for the synthetic world, with BMI constraints.

Distribution (Anny's six phenotypes, Anny units)
------------------------------------------------
* ``gender``: uniform on ``gender_range`` (default [0, 1], as Anny's own sampler; 0 male, 1 female).
* ``age``: a morphological age in years, uniform on ``age_years`` (default 18-65), mapped to Anny's
  age axis with Anny's WHO-calibrated ``MorphologicalAgeMapping`` (18 y -> 0.77, 64 y -> 0.83).
* ``height`` and ``proportions``: Anny's calibrated age- and sex-conditioned Beta distributions
  (``anny.shape_distribution.SimpleShapeDistribution``; boys' tables for gender <= 0.5, girls'
  above, exactly as that sampler does).
* ``weight`` ~ Beta(``weight_beta``) (default (2, 1): the whole [0, 1] range, skewed heavy) and
  ``muscle`` ~ Beta(``muscle_beta``) (default (1, 3): skewed low-to-mid). Anny's own calibrated
  weight/muscle tables rarely reach BMI 30; with these defaults about 16 % of adults have
  BMI >= 30 and 70 % BMI <= 27 (median about 24).

Every variate is drawn by inverse CDF from uniforms supplied by the caller (``propose``), so a
body is a pure function of its uniforms and a seeded per-item stream gives reproducible bodies.

BMI constraints: ``sample_shapes`` does batched rejection sampling: each pending body draws
``candidates_per_round`` candidates per round from its own stream, their BMI is computed in one
batch with ``fast_anthropometry`` (the formulas of ``anny.Anthropometry``: height = vertical extent
of the rest mesh, mass = 980 kg/m^3 x mesh volume, BMI = mass / height^2, waist from Anny's waist
vertex loop), and the first candidate inside the range is kept.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from scipy.special import betaincinv
from torch import Tensor

__all__ = [
    "ShapeConfig",
    "ShapeSampler",
    "fast_anthropometry",
    "sample_shapes",
    "CANDIDATES_PER_ROUND",
    "NUM_SHAPE_UNIFORMS",
]

NUM_SHAPE_UNIFORMS = 6  # uniforms per candidate body: gender, age, muscle, weight, height, proportions
CANDIDATES_PER_ROUND = 8  # default; fixed per use: changing it changes which candidate a stream accepts
BODY_DENSITY = 980.0  # kg/m^3, as anny.Anthropometry (anny 0.6.2)

# Draw(idx, shape) -> uniforms in [0, 1) of shape (len(idx), *shape) from the streams of items idx.
Draw = Callable[[Tensor, tuple[int, ...]], Tensor]


@dataclass
class ShapeConfig:
    """Adult body distribution (see the module docstring). Ranges are inclusive (lo, hi)."""

    gender_range: tuple[float, float] = (0.0, 1.0)
    age_years: tuple[float, float] = (18.0, 65.0)
    weight_beta: tuple[float, float] = (2.0, 1.0)
    muscle_beta: tuple[float, float] = (1.0, 3.0)
    max_rounds: int = 64  # rejection rounds before giving up (candidates_per_round bodies each)

    def __post_init__(self) -> None:
        for name in ("gender_range", "age_years", "weight_beta", "muscle_beta"):
            lo, hi = getattr(self, name)
            if name.endswith("_beta") and (lo <= 0 or hi <= 0):
                raise ValueError(f"ShapeConfig.{name}: Beta parameters must be > 0, got {(lo, hi)}")
            if not name.endswith("_beta") and lo > hi:
                raise ValueError(f"ShapeConfig.{name}: expected lo <= hi, got {(lo, hi)}")
        if not 0.0 <= self.gender_range[0] <= self.gender_range[1] <= 1.0:
            raise ValueError(f"ShapeConfig.gender_range: must lie in [0, 1], got {self.gender_range}")
        if self.age_years[0] < 18.0:
            raise ValueError(f"ShapeConfig.age_years: adults only (>= 18 years), got {self.age_years}")
        if self.max_rounds < 1:
            raise ValueError(f"ShapeConfig.max_rounds: expected >= 1, got {self.max_rounds}")


def _beta_quantile(u: Tensor, a: Tensor | float, b: Tensor | float) -> Tensor:
    """Inverse CDF of Beta(a, b) at u (deterministic, float64 scipy), same shape/dtype as u."""
    a_np = np.broadcast_to(np.asarray(a.detach().cpu().double() if isinstance(a, Tensor) else a), u.shape)
    b_np = np.broadcast_to(np.asarray(b.detach().cpu().double() if isinstance(b, Tensor) else b), u.shape)
    x = betaincinv(a_np, b_np, u.detach().cpu().double().numpy())
    return torch.from_numpy(np.clip(x, 0.0, 1.0)).to(dtype=u.dtype, device=u.device)


class ShapeSampler:
    """Maps uniforms to adult Anny phenotypes (B, 6) in ``model.shape_names`` order."""

    def __init__(self, model: torch.nn.Module, config: ShapeConfig | None = None) -> None:
        from anny.shape_distribution import SimpleShapeDistribution

        self.config = config or ShapeConfig()
        self.model = model
        names = list(model.shape_names)
        expected = ["gender", "age", "muscle", "weight", "height", "proportions"]
        if names[:6] != expected:
            raise ValueError(f"model.shape_names: expected Anny phenotypes {expected} first, got {names}")
        self.num_shape = len(names)
        self._dist = SimpleShapeDistribution(model.raw)

    def anny_age(self, years: Tensor) -> Tensor:
        """Morphological age in years -> Anny's age axis (Anny's calibrated mapping)."""
        mapping = self._dist.morphological_age_mapping
        return mapping.morphological_to_anny_age(years.to(mapping.anny_age_anchors.dtype)).to(years.dtype)

    def propose(self, u: Tensor) -> Tensor:
        """(B, 6) uniforms in [0, 1) -> (B, S) shape parameters (local blendshapes, if any, zero)."""
        if u.ndim != 2 or u.shape[1] != NUM_SHAPE_UNIFORMS:
            raise ValueError(f"u: expected (B, {NUM_SHAPE_UNIFORMS}) uniforms, got {tuple(u.shape)}")
        c = self.config
        u = u.double()
        gender = c.gender_range[0] + (c.gender_range[1] - c.gender_range[0]) * u[:, 0]
        years = c.age_years[0] + (c.age_years[1] - c.age_years[0]) * u[:, 1]
        age = self.anny_age(years)
        muscle = _beta_quantile(u[:, 2], *c.muscle_beta)
        weight = _beta_quantile(u[:, 3], *c.weight_beta)
        d = self._dist
        male = gender <= 0.5

        def conditional(name: str, uu: Tensor) -> Tensor:
            boys = getattr(d, f"boys_conditional_{name}_distribution").get_distribution_params(age.float())
            girls = getattr(d, f"girls_conditional_{name}_distribution").get_distribution_params(age.float())
            a = torch.where(male, boys[0].double(), girls[0].double())
            b = torch.where(male, boys[1].double(), girls[1].double())
            return _beta_quantile(uu, a, b)

        height = conditional("height", u[:, 4])
        proportions = conditional("proportions", u[:, 5])
        pheno = torch.stack([gender, age, muscle, weight, height, proportions], dim=1)
        out = torch.zeros(u.shape[0], self.num_shape, dtype=torch.float64)
        out[:, :6] = pheno
        ref = self.model.faces
        return out.to(device=ref.device, dtype=self.model.upright_orient.dtype)


def fast_anthropometry(model: torch.nn.Module, shape: Tensor) -> dict[str, Tensor]:
    """Height (m), waist (m), mass (kg) and BMI of ``shape`` (B, S): ``model.anthropometry``'s
    numbers (anny.Anthropometry formulas on the full mesh) with the mesh volume computed once."""
    import anny

    full = model.full()
    rest = full.rest_vertices(shape)
    a = _anthropometry_cache(full, anny)
    height = rest[..., 2].amax(1) - rest[..., 2].amin(1)
    tri = rest[:, full.faces]  # (B, F, 3, 3)
    v0, v1, v2 = tri[:, :, 0], tri[:, :, 1], tri[:, :, 2]
    volume = ((torch.linalg.cross(v0, v1, dim=-1) * v2).sum(-1) / 6.0).sum(-1).abs()
    mass = volume * BODY_DENSITY
    return {
        "height_m": height,
        "waist_m": a.waist_circumference(rest),
        "mass_kg": mass,
        "bmi": mass / height**2,
    }


_ANTHRO: dict[int, object] = {}


def _anthropometry_cache(full: torch.nn.Module, anny_mod: object) -> object:
    key = id(full.raw)
    if key not in _ANTHRO:
        _ANTHRO[key] = anny_mod.Anthropometry(full.raw)  # type: ignore[attr-defined]
    return _ANTHRO[key]


def sample_shapes(
    sampler: ShapeSampler,
    draw: Draw,
    batch_size: int,
    bmi_range: tuple[float, float] = (0.0, float("inf")),
    candidates_per_round: int = CANDIDATES_PER_ROUND,
) -> tuple[Tensor, dict[str, Tensor]]:
    """Rejection-sample ``batch_size`` bodies with ``bmi_range[0] <= BMI <= bmi_range[1]``.

    ``draw(idx, (candidates_per_round, 6))`` supplies each pending item's candidate uniforms (keep
    it fixed for a given use: it decides which candidate of a stream is accepted).
    Returns shape (B, S) and its ``fast_anthropometry`` (tensors (B,)). Raises RuntimeError when
    some body found no candidate within ``config.max_rounds`` rounds (an unreachable range).
    """
    lo, hi = bmi_range
    if lo > hi:
        raise ValueError(f"bmi_range: expected lo <= hi, got {bmi_range}")
    model = sampler.model
    dtype = model.upright_orient.dtype
    shape = torch.zeros(batch_size, sampler.num_shape, dtype=dtype)
    anthro = {k: torch.zeros(batch_size, dtype=dtype) for k in ("height_m", "waist_m", "mass_kg", "bmi")}
    pending = torch.arange(batch_size)
    k = int(candidates_per_round)
    if k < 1:
        raise ValueError(f"candidates_per_round: expected >= 1, got {candidates_per_round}")
    for _ in range(sampler.config.max_rounds):
        if pending.numel() == 0:
            break
        u = draw(pending, (k, NUM_SHAPE_UNIFORMS)).reshape(-1, NUM_SHAPE_UNIFORMS)
        cand = sampler.propose(u)
        a = fast_anthropometry(model, cand)
        ok = ((a["bmi"] >= lo) & (a["bmi"] <= hi)).reshape(-1, k)
        has = ok.any(1)
        first = ok.float().argmax(1)  # first passing candidate of each pending item
        sel = torch.arange(pending.numel()) * k + first
        done = pending[has]
        shape[done] = cand[sel[has]]
        for key in anthro:
            anthro[key][done] = a[key][sel[has]]
        pending = pending[~has]
    if pending.numel():
        raise RuntimeError(
            f"bmi_range {bmi_range}: no body found for {pending.numel()} item(s) after "
            f"{sampler.config.max_rounds * k} candidates each; the range is (nearly) unreachable "
            "with this ShapeConfig"
        )
    return shape, anthro
