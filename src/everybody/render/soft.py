"""Differentiable SoftRas-style silhouettes and six-part masks: the model and its PyTorch reference.

Model (per face j and pixel centre q; pixel conventions as in ``everybody.render.pairs``)
--------------------------------------------------------------------------------------
* Coverage ``D_j = sigmoid(s d^2 / sigma)``: ``d`` is the distance in pixels from q to the
  triangle's boundary, ``s = +1`` inside, ``-1`` outside; ``sigma`` is in px^2 (SoftRas).
  Pairs are enumerated only where ``D_j`` can reach ``eps``: q within
  ``d_max = sqrt(sigma ln((1-eps)/eps))`` of every edge line and of the face's bounding box.
* Silhouette ``S = 1 - prod_j (1 - D_j)``, accumulated as ``sum_j log(1 - D_j)`` (stable).
* Depth of face j at q: ``zeta_j``, the face's normalised *inverse* depth
  ``(1/z - 1/z_far) / (1/z_near - 1/z_far)`` (1 nearest, 0 farthest; near/far are the
  extremes over the image's rendered vertices). Inverse depth is linear
  in screen space, so the face's plane gives the perspective-correct value inside the
  triangle; outside, the plane is clamped to the range of the face's three vertex values.
* Parts (SoftRas's depth softmax, used to split the silhouette):
  ``w_j = D_j exp(zeta_j / gamma)``, ``P_k = S * sum_{j in part k} w_j / sum_j w_j``,
  evaluated as ``exp(log w_j - c)`` with a fixed ``c`` when the range of ``log w_j`` fits the
  dtype (gamma >= 0.008 in float32), else with the per-pixel maximum of ``log w_j`` subtracted. The background is the
  ``1 - S`` left by the silhouette, so ``sum_k P_k = S`` and a part hidden behind a nearer
  part (by much more than gamma in zeta) gets ~0.
* Faces with a vertex at depth <= near, zero-area faces and (by default) back faces,
  which wind clockwise on screen, are dropped; for a closed mesh the front faces alone
  cover the silhouette and the visible surface.
* Internal edges (``merge_internal_edges``, default): for a pixel inside face j, ``d`` is the
  distance to the nearest edge of j that is not shared with another rendered face, so a
  mesh's interior is covered (``S`` = 1) instead of dipping to 0.75 along every edge
  between two faces; outside a face all its edges count, as before. At a part boundary
  the pixel's own face then dominates the depth softmax (2:1 on the edge itself). On
  Anny's decimated mesh in a 128 px crop (sigma 0.2), plain per-face coverage leaves the
  eroded interior at S = 0.88 on average, and L_shape of the true body is lower for
  thinner bodies (README, "Unbiased soft masks"; ``benchmarks/bench_shape_bias.py``).

Known behaviour (as in SoftRas): the depth softmax lets an occluding part win wherever its
D_j is not negligible, so over an occluded part it reaches up to about d_max beyond its
edge (while its silhouette blur is the usual one).

Implementation: each face's box rows are narrowed to the columns within d_max of all three
edge lines (``soft_table.row_spans``); these spans are the pairs, for both back ends.

* ``backend="torch"``, the reference (``soft_reference``; the fallback: float64, no warp): the spans are
  grouped by width into chunks (``pairs.group_spans``); along a span every per-pair quantity
  (signed edge distances, edge parameters, plane depth) is affine in the column, so a chunk
  is a handful of broadcast ops on (3, width, spans) blocks, without gathers. Per-pixel sums
  use ``index_add_`` and the maximum ``scatter_reduce_`` on accumulators over the touched
  pixels only. The backward pass is hand-written: the forward keeps a few numbers per pair
  (about 32 bytes) and no pair-sized autograd graph is built.
* ``backend="kernel"`` (the default where it runs): ``soft_kernel``'s fused warp kernels,
  one thread per face walking its spans, every pair in registers, nothing pair-sized in
  memory; they build the face table themselves and skip the pairs of pixels whose masks
  are exact without them (covered for sure, S = 1 in float32, by faces of one part). The
  span bounds come from the same function (``soft_table._bounds_from_rows``) and each row's
  first and last column from the same single-rounding multiply-add, so both enumerate the
  same pairs.

Modules: ``soft_config`` (``SoftRenderConfig``), ``soft_table`` (the face table, spans and the
plans of both back ends), ``soft_reference`` (the PyTorch back end), ``soft_kernel`` (the warp
back end); this module picks the back end and holds the public functions and ``soft_iou_loss``.
"""

from __future__ import annotations

import warnings
from dataclasses import replace

import torch

from everybody.body.parts import NUM_PARTS
from everybody.render import pairs as P
from everybody.render.soft_config import LOG_D_FLOOR, SoftRenderConfig, fits_one_pass
from everybody.render.soft_reference import SoftRaster
from everybody.render.soft_table import prepare_kernel, prepare_reference

__all__ = ["kernel_unavailable", "soft_iou_loss", "soft_part_masks", "soft_silhouette"]

_KERNEL_ERROR: dict[str, str] = {}  # device type -> why the kernels cannot run there


def kernel_unavailable(device: torch.device | str = "cpu") -> str | None:
    """Why the fused kernels cannot run on ``device`` (None: they can). The first call per
    device imports warp and compiles the kernel module (or loads it from warp's cache)."""
    dev = torch.device(device)
    if dev.type not in ("cpu", "cuda"):
        return f"device {dev.type!r} is not supported by the kernels"
    key = "cpu" if dev.type == "cpu" else f"cuda:{dev.index if dev.index is not None else torch.cuda.current_device()}"
    if key not in _KERNEL_ERROR:
        try:
            from everybody.render import soft_kernel  # warp: optional, imported on first use

            soft_kernel.load(key)
            _KERNEL_ERROR[key] = ""
        except Exception as e:  # noqa: BLE001 - any failure (import, compiler) means the reference
            _KERNEL_ERROR[key] = f"{type(e).__name__}: {e}"
    return _KERNEL_ERROR[key] or None


def _use_kernel(cfg: SoftRenderConfig, pix: torch.Tensor, depth: torch.Tensor) -> bool:
    if cfg.backend == "torch":
        return False
    why = None
    if pix.dtype != torch.float32 or depth.dtype != torch.float32:
        why = f"the kernels take float32 pix and depth, got {pix.dtype} and {depth.dtype}"
    else:
        why = kernel_unavailable(pix.device)
    if why is None:
        return True
    if cfg.backend == "kernel":
        raise RuntimeError(f"SoftRenderConfig(backend='kernel'): {why}")
    if not why.startswith("the kernels take") and why not in _WARNED:
        _WARNED.add(why)
        warnings.warn(f"soft renderer: using the PyTorch reference ({why})", RuntimeWarning, stacklevel=3)
    return False


_WARNED: set[str] = set()


def _render_kernel(
    pix: torch.Tensor,
    depth: torch.Tensor,
    faces: torch.Tensor,
    face_parts: torch.Tensor | None,
    size: tuple[int, int],
    cfg: SoftRenderConfig,
) -> torch.Tensor:
    from everybody.render.soft_kernel import SoftRasterKernel  # warp: optional, checked by _use_kernel

    xy, zeta, plan = prepare_kernel(pix, depth, faces, face_parts, size, cfg)
    inv_g = 1.0 / cfg.gamma
    with_parts = face_parts is not None
    one_pass = with_parts and fits_one_pass(inv_g, torch.float32)
    offset = 0.5 * (inv_g + LOG_D_FLOOR)
    return SoftRasterKernel.apply(xy, zeta, plan, cfg.gamma, with_parts, one_pass, offset)


def _check_parts(faces: torch.Tensor, face_parts: torch.Tensor) -> None:
    if face_parts.shape != (faces.shape[0],):
        raise ValueError(f"face_parts: expected ({faces.shape[0]},) part ids, got {tuple(face_parts.shape)}")
    if face_parts.numel() and (int(face_parts.min()) < 0 or int(face_parts.max()) >= NUM_PARTS):
        raise ValueError(f"face_parts: part ids must lie in 0..{NUM_PARTS - 1}")


def _config(config: SoftRenderConfig | None, sigma: float | None, gamma: float | None) -> SoftRenderConfig:
    cfg = config or SoftRenderConfig()
    if sigma is not None:
        cfg = replace(cfg, sigma=float(sigma))
    if gamma is not None:
        cfg = replace(cfg, gamma=float(gamma))
    return cfg.check()


def soft_part_masks(
    pix: torch.Tensor,
    depth: torch.Tensor,
    faces: torch.Tensor,
    face_parts: torch.Tensor,
    size: tuple[int, int],
    sigma: float | None = None,
    gamma: float | None = None,
    config: SoftRenderConfig | None = None,
) -> torch.Tensor:
    """(B, 6, H, W) soft visible-part probabilities in [0, 1], differentiable in pix and depth.

    pix: (B, N, 2) pixel positions; depth: (B, N) camera depth (> 0 in front); faces: (F, 3);
    face_parts: (F,) part ids 0..5; size: (H, W). ``sigma`` / ``gamma`` override ``config``.
    The six maps sum to the soft silhouette.
    """
    H, W = P.check_mesh_inputs(pix, depth, faces, size)
    _check_parts(faces, face_parts)
    cfg = _config(config, sigma, gamma)
    if _use_kernel(cfg, pix, depth):
        probs = _render_kernel(pix, depth, faces, face_parts, (H, W), cfg)
    else:
        coef, plan = prepare_reference(pix, depth, faces, face_parts, (H, W), cfg)
        probs = SoftRaster.apply(coef, plan, cfg.gamma, True)
    return probs.view(pix.shape[0], NUM_PARTS, H, W).to(pix.dtype)


def soft_silhouette(
    pix: torch.Tensor,
    depth: torch.Tensor,
    faces: torch.Tensor,
    size: tuple[int, int],
    sigma: float | None = None,
    config: SoftRenderConfig | None = None,
) -> torch.Tensor:
    """(B, H, W) soft silhouette ``1 - prod_j (1 - D_j)`` in [0, 1], differentiable in pix.

    Same arguments as ``soft_part_masks`` (no parts, no depth ordering needed).
    """
    H, W = P.check_mesh_inputs(pix, depth, faces, size)
    cfg = _config(config, sigma, None)
    if _use_kernel(cfg, pix, depth):
        sil = _render_kernel(pix, depth, faces, None, (H, W), cfg)
    else:
        coef, plan = prepare_reference(pix, depth, faces, None, (H, W), cfg)
        sil = SoftRaster.apply(coef, plan, cfg.gamma, False)
    return sil.view(pix.shape[0], H, W).to(pix.dtype)


def soft_iou_loss(
    probs: torch.Tensor, target: torch.Tensor, present: torch.Tensor | None = None, eps: float = 1e-6
) -> torch.Tensor:
    """The paper's L_shape, (B,): ``sum_i 1 - sum(S^_i S_i) / sum(S^_i + S_i - S^_i S_i)``.

    probs: (B, 6, H, W) soft part masks; target: (B, 6, H, W) part masks in [0, 1], or
    (B, 1, H, W) a silhouette, compared with the union of the soft parts (one IoU term);
    present: optional (B, 6) bool, parts absent from the annotation are left out (ignored
    for a silhouette target). A part empty in both prediction and target scores 0.
    """
    if probs.ndim != 4 or probs.shape[1] != NUM_PARTS:
        raise ValueError(f"probs: expected (B, 6, H, W) soft part masks, got {tuple(probs.shape)}")
    if target.ndim != 4 or target.shape[0] != probs.shape[0] or target.shape[2:] != probs.shape[2:]:
        raise ValueError(
            f"target: expected (B, 6 or 1, H, W) matching probs {tuple(probs.shape)}, got {tuple(target.shape)}"
        )
    target = target.to(probs.dtype)
    if target.shape[1] == 1:
        pred = probs.sum(1, keepdim=True).clamp(0.0, 1.0)
        mask = None
    elif target.shape[1] == NUM_PARTS:
        pred = probs
        mask = None
        if present is not None:
            if present.shape != probs.shape[:2]:
                raise ValueError(
                    f"present: expected {tuple(probs.shape[:2])} bool, got {tuple(present.shape)}"
                )
            mask = present.to(device=probs.device, dtype=torch.bool)
    else:
        raise ValueError(f"target: expected 6 part channels or 1 silhouette channel, got {target.shape[1]}")
    inter = (pred * target).sum((2, 3))
    union = (pred + target - pred * target).sum((2, 3))
    term = torch.where(union > eps, 1.0 - inter / union.clamp_min(eps), torch.zeros_like(union))
    if mask is not None:
        term = torch.where(mask, term, torch.zeros_like(term))
    return term.sum(1)
