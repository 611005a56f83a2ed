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
edge lines (``_row_spans``); these spans are the pairs, for both back ends.

* ``backend="torch"``, the reference (and the fallback: float64, no warp): the spans are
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
  span bounds come from the same function (``_bounds_from_rows``) and each row's first and
  last column from the same single-rounding multiply-add, so both enumerate the same pairs.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, replace
from typing import Literal

import torch
import torch.nn.functional as F

from everybody.body.parts import NUM_PARTS
from everybody.camera import NEAR_PLANE
from everybody.render import pairs as P

_AREA_EPS = 1e-8  # px^2: twice-area below which a face counts as degenerate
_PLANE_AREA = 1e-2  # px^2: smallest twice-area used for a face's depth plane
_LOG_D_FLOOR = -30.0  # log D below which a pair's depth-softmax weight may underflow to 0
_EXP_RANGE = {torch.float32: 80.0, torch.float64: 700.0}  # |t| for which exp(t) and sums stay finite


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
#   z = clamp(z0 + z1 u, zlo, zhi)   normalised inverse depth
# so that d_k^2 / sigma = N_k^2 + (T_k - clamp(T_k, -H_k, H_k))^2.
_NAFF = 7
_A, _C, _Z0 = slice(0, 3), slice(3, 6), 6  # rows of aff
_B, _D, _Z1, _H, _ZLO, _ZHI = slice(0, 3), slice(3, 6), 6, slice(7, 10), 10, 11  # rows of cst


@dataclass
class _Plan:
    """Everything but the differentiable face table: spans, chunks, pixel addressing."""

    spans: P.SpanPlan
    v: torch.Tensor  # (S,) local y of each span's pixel centres (row - box top + 1/2)
    u0: torch.Tensor  # (S,) first column of each span, counted from the box's left column
    base: torch.Tensor  # (S,) compact index of each span's first pixel among the active pixels
    pbase: torch.Tensor  # (S,) the same into the (6, n_active) part accumulator
    active: torch.Tensor  # (n_active,) flat (B, H, W) index of every pixel some pair touches
    pen: torch.Tensor | None  # (3, S) added to d_k^2 / sigma of merged internal edges inside the face
    batch: int
    npix: int  # B * H * W
    _targets: torch.Tensor | None = None

    @property
    def n_active(self) -> int:
        return int(self.active.numel())

    def part_targets(self) -> torch.Tensor:
        """(6 * n_active,) flat (B, 6, H, W) index of every active pixel in each part plane."""
        if self._targets is None:
            hw = self.npix // self.batch
            b = torch.div(self.active, hw, rounding_mode="floor")
            k = torch.arange(NUM_PARTS, device=self.active.device)[:, None]
            self._targets = ((self.active + (NUM_PARTS - 1) * hw * b)[None] + hw * k).reshape(-1)
        return self._targets


def _active_pixels(start: torch.Tensor, length: torch.Tensor, npix: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Pixels covered by the runs [start, start + length) of flat indices: (active (n,) flat
    indices, compact index (len(start),) of each run's first pixel)."""
    diff = torch.zeros(npix + 1, dtype=torch.int32, device=start.device)
    one = torch.ones_like(start, dtype=torch.int32)
    diff.index_add_(0, start, one)
    diff.index_add_(0, start + length, -one)
    covered = torch.cumsum(diff[:npix], 0, dtype=torch.int32).clamp_(max=1)  # 0 / 1
    cid = torch.cumsum(covered, 0, dtype=torch.int32)
    return torch.nonzero(covered).squeeze(1), cid.index_select(0, start).long() - 1


def _normalised_inverse_depth(z: torch.Tensor, kb: torch.Tensor, batch: int) -> torch.Tensor:
    """(3, K) zeta of every face vertex: inverse depth normalised per image to [0, 1] (the
    normaliser, near and far over the image's rendered vertices, is differentiated too)."""
    iz = 1.0 / z.T  # (3, K)
    hi = torch.full((batch,), -math.inf, dtype=iz.dtype, device=iz.device).scatter_reduce(
        0, kb, iz.amax(0), "amax", include_self=True
    )
    lo = torch.full((batch,), math.inf, dtype=iz.dtype, device=iz.device).scatter_reduce(
        0, kb, iz.amin(0), "amin", include_self=True
    )
    rng = torch.where(torch.isfinite(hi - lo), hi - lo, torch.ones_like(hi))
    scale = 1.0 / torch.maximum(rng, 1e-9 * hi.detach().abs().clamp_min(1e-30).nan_to_num(1.0, 1.0, 1.0))
    return (iz - lo.index_select(0, kb)) * scale.index_select(0, kb)  # (3, K) in [0, 1]


def _edge_rows(
    xy: torch.Tensor, zeta: torch.Tensor, sel: P.FaceSelection, cfg: SoftRenderConfig
) -> tuple[torch.Tensor, ...]:
    """Rows of the face table, from the same expressions as ``_face_table`` (so bit-identical;
    the fused kernels' plan uses them): N's slope in v, offset and u coefficient (3, K) each,
    which bound a face's spans (``_bounds_from_rows``); the depth plane's slope, offset and
    u coefficient (3, K) (its rounding is amplified 1 / gamma times in the depth softmax); and
    the faces' signs (K,)."""
    sgn = torch.sign(sel.area).to(xy.dtype)
    org = torch.stack([sel.x0, sel.y0], 0).to(xy.dtype)
    px = xy[..., 0].T - org[0]
    py = xy[..., 1].T - org[1]
    ex = px.roll(-1, 0) - px
    ey = py.roll(-1, 0) - py
    ell = (ex * ex + ey * ey).sqrt()
    a2 = ex[0] * (-ey[2]) + ey[0] * ex[2]
    a2 = torch.where(a2.abs() >= _PLANE_AREA, a2, _PLANE_AREA * sgn)
    h = ey * px - ex * py
    sl = sgn * ((1.0 / math.sqrt(cfg.sigma)) / ell)
    zr = zeta.roll(1, 0)
    plane = torch.stack([(ex * zr).sum(0) / a2, (h * zr).sum(0) / a2, -(ey * zr).sum(0) / a2])
    return ex * sl, h * sl, -ey * sl, plane, sgn


def _face_table(
    pix: torch.Tensor,
    depth: torch.Tensor,
    faces: torch.Tensor,
    size: tuple[int, int],
    cfg: SoftRenderConfig,
) -> tuple[torch.Tensor, P.FaceSelection]:
    """Face table (26, K) of the rendered faces (differentiable in pix and depth) and the faces."""
    B = pix.shape[0]
    sel = P.select_faces(pix, depth, faces, size, cfg.near, cfg.blur_radius, cfg.cull_backfaces, _AREA_EPS)
    xy, z = P.gather_faces(pix, depth, sel.vidx)
    sgn = torch.sign(sel.area).to(pix.dtype)
    org = torch.stack([sel.x0, sel.y0], 0).to(pix.dtype)  # (2, K) local origin: the box corner
    zeta = _normalised_inverse_depth(z, sel.batch, B)

    # per-face terms, (3, K) or (K,), in the face's local frame (as in ``_edge_rows``)
    px = xy[..., 0].T - org[0]
    py = xy[..., 1].T - org[1]
    ex = px.roll(-1, 0) - px  # e_k = p_{k+1} - p_k
    ey = py.roll(-1, 0) - py
    ell = (ex * ex + ey * ey).sqrt()
    a2 = ex[0] * (-ey[2]) + ey[0] * ex[2]  # cross(e_0, p_2 - p_0) = twice the signed area
    # the depth plane of a sliver is ill-conditioned: below 0.01 px^2 (twice the area) it is
    # taken flatter (its values stay clamped to the face's range), which bounds the gradients
    a2 = torch.where(a2.abs() >= _PLANE_AREA, a2, _PLANE_AREA * sgn)
    h = ey * px - ex * py  # cross(e_k, q - p_k) = ex_k v + h_k - ey_k u
    rs = 1.0 / math.sqrt(cfg.sigma)
    si = rs / ell
    sl = sgn * si
    zr = zeta.roll(1, 0)  # the vertex opposite edge k is k + 2 = k - 1 (mod 3)
    slope = [ex * sl, ey * si, ((ex * zr).sum(0) / a2)[None]]
    offset = [h * sl, -(ey * py + ex * px) * si - 0.5 * rs * ell, ((h * zr).sum(0) / a2)[None]]
    const = [
        -ey * sl,
        ex * si,
        (-(ey * zr).sum(0) / a2)[None],
        0.5 * rs * ell,
        zeta.amin(0)[None],
        zeta.amax(0)[None],
    ]
    table = torch.cat(slope + offset + const, 0)
    return table, sel


@torch.no_grad()
def _row_spans(table: torch.Tensor, sel: P.FaceSelection, cfg: SoftRenderConfig) -> tuple[torch.Tensor, ...]:
    """Every row of every face box, narrowed to the columns where each edge's signed distance
    is >= -d_max (the triangle grown by d_max, mitred; it contains all pairs with D >= eps).

    Returns (face, row, v, lo, width), each (R,): face index (into K) and pixel row (long);
    v, the row's local y (row - box top + 1/2); lo, the span's first column counted from the
    box's left column; width, its number of columns (0: an empty row); lo and width as floats
    (integral values) of the table's dtype.
    """
    q_lo, q_hi = _column_bounds(table, cfg)
    face, row = P.box_rows(sel.y0, sel.ny)
    v = (row - sel.y0.index_select(0, face)).to(table.dtype) + 0.5
    g_lo = q_lo.index_select(1, face)
    g_hi = q_hi.index_select(1, face)
    lim = sel.nx.index_select(0, face).to(table.dtype)
    # q0 + q1 v: torch's addcmul rounds once (a fused multiply-add on AVX2/AVX512 CPUs and
    # CUDA); the fused kernels evaluate it the same way and so enumerate exactly these pairs
    lo_j = torch.addcmul(g_lo[:3], g_lo[3:], v).amax(0).clamp_(-1.0, 1e6).ceil_().clamp_min_(0.0)
    hi_j = torch.minimum(torch.addcmul(g_hi[:3], g_hi[3:], v).amin(0).clamp_(-1.0, 1e6).floor_(), lim - 1.0)
    width = (hi_j - lo_j + 1.0).clamp_min_(0.0)
    return face, row, v, lo_j, width


@torch.no_grad()
def _column_bounds(table: torch.Tensor, cfg: SoftRenderConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """Per face, (6, K) each: the columns j of a row at local height v that a face's pairs use
    are those with max_k(q_lo[k] + q_lo[3 + k] v) <= j <= min_k(q_hi[k] + q_hi[3 + k] v)."""
    td = table.detach()
    return _bounds_from_rows(td[0:3], td[_NAFF : _NAFF + 3], td[2 * _NAFF : 2 * _NAFF + 3], cfg)


def _bounds_from_rows(
    slope: torch.Tensor, offset: torch.Tensor, bk: torch.Tensor, cfg: SoftRenderConfig
) -> tuple[torch.Tensor, torch.Tensor]:
    """``_column_bounds`` from the rows of N: slope (in v), offset and u coefficient, (3, K)."""
    # column j of a row at local height v is kept when every edge has b j >= r, i.e.
    # j >= q (b > 0) or j <= q (b < 0) with q affine in v (b ~ 0: an infeasible r gives
    # a huge q and an empty row, a feasible one no constraint)
    bk = torch.where(bk.abs() > 1e-12, bk, 1e-12)
    dmax = 1.0001 * math.sqrt(math.log((1.0 - cfg.eps) / cfg.eps))  # in units of sqrt(sigma)
    alpha = (-dmax - 0.5 * bk - offset) / bk
    beta = -slope / bk
    big = torch.full_like(alpha, 1e9)
    pos = bk > 0
    q_lo = torch.cat([torch.where(pos, alpha, -big), torch.where(pos, beta, 0.0)], 0)  # (6, K)
    q_hi = torch.cat([torch.where(pos, big, alpha), torch.where(pos, 0.0, beta)], 0)
    return q_lo, q_hi


def _face_parts(face_parts: torch.Tensor | None, sel: P.FaceSelection, num_faces: int) -> torch.Tensor:
    """(K,) part id of every selected face (0 without parts)."""
    if face_parts is None:
        return torch.zeros_like(sel.keep)
    fpart = face_parts.to(device=sel.keep.device, dtype=torch.long)
    return fpart.index_select(0, sel.keep - sel.batch * num_faces)


def _prepare(
    pix: torch.Tensor,
    depth: torch.Tensor,
    faces: torch.Tensor,
    face_parts: torch.Tensor | None,
    size: tuple[int, int],
    cfg: SoftRenderConfig,
) -> tuple[torch.Tensor, _Plan]:
    """Face table (26, K) of the rendered faces (differentiable in pix and depth) and the
    reference back end's plan (spans sorted by width and chunked)."""
    H, W = size
    B = pix.shape[0]
    table, sel = _face_table(pix, depth, faces, size, cfg)
    kb = sel.batch
    with torch.no_grad():
        face, row, _, lo_j, width = _row_spans(table, sel, cfg)
        spans = P.group_spans(face, row, lo_j.long(), width.long(), cfg.chunk_pairs)
        sf = spans.face
        part = _face_parts(face_parts, sel, faces.shape[0]).index_select(0, sf)
        start = (kb * (H * W) + sel.x0).index_select(0, sf) + spans.row * W + spans.col
        widths = torch.repeat_interleave(
            torch.tensor([c[2] for c in spans.chunks], dtype=torch.long, device=sf.device),
            torch.tensor([c[1] - c[0] for c in spans.chunks], dtype=torch.long, device=sf.device),
        )
        active, cbase = _active_pixels(start, widths, B * H * W)
        pen = None
        if cfg.merge_internal_edges and cfg.cull_backfaces and sel.keep.numel():
            pen = _internal_edge_penalty(sel, faces, B).index_select(1, sf).to(pix.dtype)
        plan = _Plan(
            spans=spans,
            v=(spans.row - sel.y0.index_select(0, sf)).to(pix.dtype) + 0.5,
            u0=spans.col.to(pix.dtype),
            base=cbase,
            pbase=part * active.numel() + cbase,
            active=active,
            pen=pen,
            batch=B,
            npix=B * H * W,
        )
    return table, plan


def _prepare_kernel(
    pix: torch.Tensor,
    depth: torch.Tensor,
    faces: torch.Tensor,
    face_parts: torch.Tensor | None,
    size: tuple[int, int],
    cfg: SoftRenderConfig,
):
    """The rendered faces' vertices (K, 6) and normalised inverse depths (K, 3), both
    differentiable, and the fused kernels' plan: per face, its box, part, merged edges, the
    column bounds of its rows (bit-identical to the reference's, so both back ends enumerate
    the same pairs) and its depth plane's rows (bit-identical too: the depth softmax
    amplifies their rounding 1 / gamma times); the kernels build the rest of the table."""
    from everybody.render import soft_kernel as SK

    sel = P.select_faces(pix, depth, faces, size, cfg.near, cfg.blur_radius, cfg.cull_backfaces, _AREA_EPS)
    xy, z = P.gather_faces(pix, depth, sel.vidx)
    zeta = _normalised_inverse_depth(z, sel.batch, pix.shape[0])
    with torch.no_grad():
        slope, offset, bk, plane, sgn = _edge_rows(xy.detach(), zeta.detach(), sel, cfg)
        q_lo, q_hi = _bounds_from_rows(slope, offset, bk, cfg)
        part = _face_parts(face_parts, sel, faces.shape[0]) if face_parts is not None else None
        pen = None
        if cfg.merge_internal_edges and cfg.cull_backfaces and sel.keep.numel():
            pen = _internal_edge_penalty(sel, faces, pix.shape[0]).to(pix.dtype)
        plan = SK.KernelPlan(sel, sgn, plane, q_lo, q_hi, part, pen, pix.shape[0], size, 1.0 / math.sqrt(cfg.sigma))
    return xy.reshape(-1, 6), zeta.T, plan


_INTERNAL_PEN = 1e3  # in units of d^2 / sigma: D = 1 to float precision once x > 40


def _internal_edge_penalty(sel: P.FaceSelection, faces: torch.Tensor, batch: int) -> torch.Tensor:
    """(3, K) ``_INTERNAL_PEN`` on the edges of the selected faces whose neighbour (across the
    edge) is rendered too, 0 elsewhere."""
    F = faces.shape[0]
    nb = P.edge_neighbours_cached(faces.to(sel.keep.device))  # (F, 3)
    rendered = torch.zeros(batch * F, dtype=torch.bool, device=sel.keep.device)
    rendered[sel.keep] = True
    local = sel.keep - sel.batch * F
    n = nb.index_select(0, local)  # (K, 3)
    ok = (n >= 0) & rendered[(sel.batch[:, None] * F + n.clamp_min(0))]
    return ok.T.to(torch.float32) * _INTERNAL_PEN


def _span_coef(table: torch.Tensor, plan: _Plan) -> tuple[torch.Tensor, torch.Tensor]:
    """Coefficients of every span: aff (7, S), with u counted from the span's first column,
    and cst (12, S). Gathered row by row (1-D gathers are the fast ones)."""
    sf = plan.spans.face
    ft = torch.empty(table.shape[0], sf.numel(), dtype=table.dtype, device=table.device)
    for r in range(table.shape[0]):
        torch.index_select(table[r], 0, sf, out=ft[r])
    aff, cst = ft[_NAFF : 2 * _NAFF], ft[2 * _NAFF :]
    aff.addcmul_(ft[:_NAFF], plan.v[None]).addcmul_(cst[:_NAFF], plan.u0[None])
    return aff, cst


def _linear_terms(aff: torch.Tensor, cst: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """(7, w, sp): N (3), T (3) and the plane depth z at the pairs of a chunk. u: (w, 1)."""
    return torch.addcmul(aff[:, None, :], cst[:_NAFF, None, :], u)


def _geometry(lin: torch.Tensor, cst: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Edge terms of a chunk, each (3, w, sp): N, T, ov = T - clamp(T, -H, H) (overshoot of the
    foot beyond the segment) and d2k = N^2 + ov^2 = d_k^2 / sigma, the scaled squared distance
    to each edge segment."""
    n, t = lin[_A], lin[_C]
    hh = cst[_H, None, :]
    ov = t - torch.clamp(t, -hh, hh)
    d2k = torch.addcmul(ov * ov, n, n)
    return n, t, ov, d2k


def _plane_depth(lin: torch.Tensor, cst: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Plane value of the normalised inverse depth and its clamp to the face's range, (w, sp)."""
    zp = lin[_Z0]
    return zp, torch.clamp(zp, cst[None, _ZLO], cst[None, _ZHI])


def _chunk_index(base: torch.Tensor, s0: int, s1: int, w: int) -> torch.Tensor:
    """Flat accumulator index (w * sp,) of a chunk's pairs (column-major over spans)."""
    return (base[None, s0:s1] + torch.arange(w, device=base.device)[:, None]).reshape(-1)


def _column_centres(w: int, dt: torch.dtype, device: torch.device) -> torch.Tensor:
    """(w, 1) local x of the pixel centres of a span."""
    return (torch.arange(w, dtype=dt, device=device) + 0.5)[:, None]


class _SoftRaster(torch.autograd.Function):
    """Face table (26, K) -> soft part masks (B, 6, H * W) or the soft silhouette (B * H * W,).

    The forward pass keeps, per pair, what the backward needs (x, the normalised weight, the
    nearest edge as a one-hot, its N and overshoot, the depth clamp state), so the backward
    is a few products and reductions per chunk.
    """

    @staticmethod
    def forward(ctx, table: torch.Tensor, plan: _Plan, gamma: float, with_parts: bool):  # type: ignore[override]
        dev, dt = table.device, table.dtype
        na = plan.n_active
        logsum = torch.zeros(na, dtype=dt, device=dev)
        stash = []
        inv_g = 1.0 / gamma
        # log w_j = log D_j + zeta_j / gamma lies in [_LOG_D_FLOOR, 1 / gamma] (lower pairs are
        # negligible and may underflow to 0); when that range fits the
        # dtype's exp range around a fixed offset, weights are exp(log w - offset) in one pass,
        # else (very small gamma) the per-pixel maximum is subtracted (a second pass)
        offset = 0.5 * (inv_g + _LOG_D_FLOOR)  # the middle of that range
        one_pass = with_parts and 0.5 * (inv_g - _LOG_D_FLOOR) <= _EXP_RANGE.get(dt, 0.0)
        acc = torch.zeros(na * NUM_PARTS, dtype=dt, device=dev) if with_parts else None
        wmax = None if one_pass or not with_parts else torch.full((na,), -math.inf, dtype=dt, device=dev)
        aff_all, cst_all = _span_coef(table, plan)
        for s0, s1, w in plan.spans.chunks:
            aff, cst = aff_all[:, s0:s1], cst_all[:, s0:s1]
            idx = _chunk_index(plan.base, s0, s1, w)
            lin = _linear_terms(aff, cst, _column_centres(w, dt, dev))
            n, _, ov, d2k = _geometry(lin, cst)
            nmin = n.amin(0)
            if plan.pen is not None:  # inside the face, merged internal edges are far away
                d2k = d2k.addcmul_(plan.pen[:, None, s0:s1], (nmin > 0).to(dt)[None])
            dmin = d2k.amin(0)
            x = torch.copysign(dmin, nmin)  # s d^2 / sigma, (w, sp)
            # one-hot of the nearest edge (the first one on ties), its N and overshoot
            sel = torch.empty_like(d2k)
            torch.eq(d2k[0], dmin, out=sel[0])
            torch.eq(d2k[1], dmin, out=sel[1])
            sel[1].sub_(sel[1] * sel[0])
            torch.sub(1.0, sel[0], out=sel[2]).sub_(sel[1])
            nsel = (sel * n).sum(0)
            ovsel = sel.mul(ov).sum(0)
            x = x.reshape(-1)
            l1 = F.logsigmoid(-x)  # log(1 - D)
            logsum.index_add_(0, idx, l1)
            item = [x, None, sel, nsel, ovsel, None]
            if with_parts:
                zp, zc = _plane_depth(lin, cst)
                lw = (l1 + x).add_(zc.reshape(-1), alpha=inv_g)  # log D + zeta / gamma
                if one_pass:
                    lw = lw.sub_(offset).exp_()
                    acc.index_add_(0, _chunk_index(plan.pbase, s0, s1, w), lw)
                else:
                    wmax.scatter_reduce_(0, idx, lw, "amax", include_self=True)
                item[1] = lw
                item[5] = zp - zc  # < 0 clamped low, > 0 clamped high, 0 inside
            stash.append(item)
        sil = -torch.expm1(logsum)
        ctx.plan, ctx.cfg, ctx.stash = plan, (gamma, with_parts), stash
        if not with_parts:
            ctx.save_for_backward(table, logsum)
            return torch.zeros(plan.npix, dtype=dt, device=dev).index_copy_(0, plan.active, sil)
        if not one_pass:
            for (s0, s1, w), item in zip(plan.spans.chunks, stash, strict=True):
                wt = torch.exp(item[1].sub_(wmax.index_select(0, _chunk_index(plan.base, s0, s1, w))))
                acc.index_add_(0, _chunk_index(plan.pbase, s0, s1, w), wt)
                item[1] = wt  # the weight relative to the pixel's largest, for the backward pass
        acc = acc.view(NUM_PARTS, na)
        total = acc.sum(0)
        # a pixel whose pairs all underflowed (D far below eps) has a zero silhouette too
        inv_total = torch.where(total > 0, 1.0 / total.clamp_min(torch.finfo(dt).tiny), 0.0)
        probs = acc * (sil * inv_total)
        ctx.save_for_backward(table, logsum, acc, inv_total)
        out = torch.zeros(plan.npix * NUM_PARTS, dtype=dt, device=dev)
        return out.index_copy_(0, plan.part_targets(), probs.reshape(-1)).view(plan.batch, NUM_PARTS, -1)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad: torch.Tensor):  # type: ignore[override]
        gamma, with_parts = ctx.cfg
        plan: _Plan = ctx.plan
        na = plan.n_active
        if with_parts:
            table, logsum, acc, inv_total = ctx.saved_tensors
            dt = table.dtype
            g = grad.reshape(-1).index_select(0, plan.part_targets()).to(dt).view(NUM_PARTS, na)
            gbar = (g * acc).sum(0) * inv_total  # dLoss / dS
            fac = -torch.expm1(logsum) * inv_total
            hk = (fac * (g - gbar)).reshape(-1)  # dLoss / d log w_j, per part and pixel
        else:
            table, logsum = ctx.saved_tensors
            dt = table.dtype
            gbar = grad.reshape(-1).index_select(0, plan.active).to(dt)
        dlog = gbar.mul_(torch.exp(logsum)).neg_()  # dLoss / d(sum_j log(1 - D_j))
        dev = table.device
        inv_g = 1.0 / gamma
        gspan = torch.empty(table.shape[0], plan.v.numel(), dtype=dt, device=dev)
        for (s0, s1, w), (x, wt, sel, nsel, ovsel, zcode) in zip(plan.spans.chunks, ctx.stash, strict=True):
            sp = s1 - s0
            gaff, gcst = gspan[_NAFF : 2 * _NAFF, s0:s1], gspan[2 * _NAFF :, s0:s1]
            ones_u = torch.ones(2, w, dtype=dt, device=dev)
            ones_u[1] = _column_centres(w, dt, dev)[:, 0]  # rows: 1, u
            idx = _chunk_index(plan.base, s0, s1, w)
            sx = torch.sigmoid(x)
            gx = dlog.index_select(0, idx).mul_(sx).neg_()  # d/dx log(1 - D) = -D
            if with_parts:
                he = hk.index_select(0, _chunk_index(plan.pbase, s0, s1, w)).mul_(wt)  # dLoss / d log w_j
                gx.addcmul_(he, 1.0 - sx)  # d/dx log D = 1 - D
                dz = he.mul_(inv_g).view(w, sp)
                m = torch.empty_like(dz)
                dzlo = dz * torch.lt(zcode, 0.0, out=m)
                dzhi = dz * torch.gt(zcode, 0.0, out=m)
                dzin = dz.sub_(dzlo).sub_(dzhi)
                r = ones_u @ dzin
                gaff[_Z0] = r[0]
                gcst[_Z1] = r[1]
                gcst[_ZLO] = dzlo.sum(0)
                gcst[_ZHI] = dzhi.sum(0)
            else:
                gaff[_Z0] = 0.0
                gcst[_Z1] = 0.0
                gcst[_ZLO] = 0.0
                gcst[_ZHI] = 0.0
            # x = sign(N_min) (N_k^2 + ov_k^2) on the nearest edge k
            gq = torch.empty(3, w, sp, dtype=dt, device=dev)
            gd = gx.view(w, sp).mul_(torch.sign(x.view(w, sp))).mul_(2.0)  # 2 dLoss / d d2k
            torch.mul(gd, nsel, out=gq[0])  # -> a, b
            torch.mul(gd, ovsel, out=gq[1])  # -> c, d
            torch.mul(gq[1], torch.sign(ovsel), out=gq[2]).neg_()  # -> half length
            rk = sel[:, None] * gq[None]  # (edge, quantity, w, sp)
            red = torch.matmul(ones_u, rk.view(9, w, sp))  # (9, 2, sp): sums and u-weighted sums
            red = red.view(3, 3, 2, sp)
            gaff[_A] = red[:, 0, 0]
            gcst[_B] = red[:, 0, 1]
            gaff[_C] = red[:, 1, 0]
            gcst[_D] = red[:, 1, 1]
            gcst[_H] = red[:, 2, 0]
        # back to the face table: span-affine rows (slope * v + offset, plus the u0 shift)
        gaff = gspan[_NAFF : 2 * _NAFF]
        torch.mul(gaff, plan.v[None], out=gspan[:_NAFF])
        gspan[2 * _NAFF : 3 * _NAFF].addcmul_(gaff, plan.u0[None])
        return torch.zeros_like(table).index_add_(1, plan.spans.face, gspan), None, None, None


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
            from everybody.render import soft_kernel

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
    from everybody.render.soft_kernel import SoftRasterKernel

    xy, zeta, plan = _prepare_kernel(pix, depth, faces, face_parts, size, cfg)
    inv_g = 1.0 / cfg.gamma
    with_parts = face_parts is not None
    one_pass = with_parts and 0.5 * (inv_g - _LOG_D_FLOOR) <= _EXP_RANGE.get(torch.float32, 0.0)
    offset = 0.5 * (inv_g + _LOG_D_FLOOR)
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
        coef, plan = _prepare(pix, depth, faces, face_parts, (H, W), cfg)
        probs = _SoftRaster.apply(coef, plan, cfg.gamma, True)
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
        coef, plan = _prepare(pix, depth, faces, None, (H, W), cfg)
        sil = _SoftRaster.apply(coef, plan, cfg.gamma, False)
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
