"""Settings of the soft rasteriser (``SoftRenderConfig``) and the numeric ranges of its depth softmax."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch

from everybody.camera import NEAR_PLANE

LOG_D_FLOOR = -30.0  # log D below which a pair's depth-softmax weight may underflow to 0
EXP_RANGE = {torch.float32: 80.0, torch.float64: 700.0}  # |t| for which exp(t) and sums stay finite


def fits_one_pass(inv_gamma: float, dtype: torch.dtype) -> bool:
    """Whether the depth-softmax log-weights, in [LOG_D_FLOOR, 1 / gamma], fit ``dtype``'s exp
    range around the fixed offset ``0.5 * (1 / gamma + LOG_D_FLOOR)`` (both back ends' rule)."""
    return 0.5 * (inv_gamma - LOG_D_FLOOR) <= EXP_RANGE.get(dtype, 0.0)


@dataclass(frozen=True)
class SoftRenderConfig:
    """Soft rasteriser settings (defaults suit 128-256 px images of a whole body).

    sigma: px^2, SoftRas blur (``D = sigmoid(+-d^2 / sigma)``); 1.0 gives D = 0.27 one pixel
        outside an edge and a blur radius d_max of 3 px.
    gamma: depth-softmax temperature in normalised inverse depth (the image's depth range
        is 1): 1e-2 is a hundredth of it, about 5 mm for a body 0.5 m deep seen from 3 m.
    eps: coverage cut-off; pairs with D < eps are skipped (sets d_max).
    chunk_pairs: face-pixel pairs processed at once (memory / cache trade-off).
    near: faces with a vertex at depth <= near are dropped.
    cull_backfaces: drop faces winding clockwise on screen (exact for closed meshes, halves work).
    merge_internal_edges: with ``cull_backfaces``, inside a face only its silhouette edges
        count for ``d``: an edge shared with another rendered face does not blur the
        interior. Without it every internal edge leaves a groove (``S = 0.75`` on the edge),
        which on a coarse mesh at fitting resolution covers about half the interior and
        biases L_shape (see the module notes).
    backend: "auto" runs the fused kernels of ``soft_kernel`` (warp) where they can (float32
        on the CPU or CUDA, warp importable and its module compiled or cached) and this
        module's PyTorch renderer, the reference, elsewhere (e.g. float64 for gradcheck);
        "kernel" insists on the kernels (RuntimeError where they cannot run); "torch" is the
        reference. Both give the same masks and gradients to float32 rounding.
    """

    sigma: float = 1.0
    gamma: float = 1e-2
    eps: float = 1e-4
    chunk_pairs: int = 1 << 15
    near: float = NEAR_PLANE
    cull_backfaces: bool = True
    merge_internal_edges: bool = True
    backend: Literal["auto", "kernel", "torch"] = "auto"

    @property
    def blur_radius(self) -> float:
        """Distance in px beyond which D < eps."""
        return math.sqrt(self.sigma * math.log((1.0 - self.eps) / self.eps))

    def check(self) -> SoftRenderConfig:
        if not self.sigma > 0:
            raise ValueError(f"SoftRenderConfig.sigma: must be > 0 px^2, got {self.sigma}")
        if not self.gamma > 0:
            raise ValueError(f"SoftRenderConfig.gamma: must be > 0, got {self.gamma}")
        if not 0 < self.eps < 0.5:
            raise ValueError(f"SoftRenderConfig.eps: must lie in (0, 0.5), got {self.eps}")
        if self.chunk_pairs < 1:
            raise ValueError(f"SoftRenderConfig.chunk_pairs: must be >= 1, got {self.chunk_pairs}")
        if self.backend not in ("auto", "kernel", "torch"):
            raise ValueError(f"SoftRenderConfig.backend: expected 'auto', 'kernel' or 'torch', got {self.backend!r}")
        return self


# Per-face table (26, K): 7 span-affine rows (value = slope * v + offset, v the local row
# centre of the span: slopes first, then offsets) and 12 constant rows. For a chunk this
# gives aff (7, sp) and cst (12, sp), in which every per-pair quantity is affine in the
# local column u (aff + cst[:7] u); lengths are in units of sqrt(sigma):
#   N_k = a_k + b_k u   signed distance to edge k's line (> 0 inside)
#   T_k = c_k + d_k u   position of the foot along edge k, from the edge's midpoint
#   H_k                 half the edge length
