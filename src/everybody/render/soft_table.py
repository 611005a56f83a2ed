"""The soft rasteriser's face table and face-pixel spans, shared by both back ends.

``face_table`` turns the rendered faces (``pairs.select_faces``) into the table below, every
per-pair quantity affine in the column along a span; ``row_spans`` narrows each face's box rows
to the columns within d_max of its three edge lines. ``prepare_reference`` plans the PyTorch
reference (``soft_reference``), ``prepare_kernel`` the fused kernels (``soft_kernel``): both
take their span bounds from ``_bounds_from_rows``, so both enumerate the same pairs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from everybody.body.parts import NUM_PARTS
from everybody.render import pairs as P
from everybody.render.soft_config import SoftRenderConfig

_AREA_EPS = 1e-8  # px^2: twice-area below which a face counts as degenerate
_PLANE_AREA = 1e-2  # px^2: smallest twice-area used for a face's depth plane


# Per-face table (26, K): 7 span-affine rows (value = slope * v + offset, v the local row
# centre of the span: slopes first, then offsets) and 12 constant rows. For a chunk this
# gives aff (7, sp) and cst (12, sp), in which every per-pair quantity is affine in the
# local column u (aff + cst[:7] u); lengths are in units of sqrt(sigma):
#   N_k = a_k + b_k u   signed distance to edge k's line (> 0 inside)
#   T_k = c_k + d_k u   position of the foot along edge k, from the edge's midpoint
#   H_k                 half the edge length
#   z = clamp(z0 + z1 u, zlo, zhi)   normalised inverse depth
# so that d_k^2 / sigma = N_k^2 + (T_k - clamp(T_k, -H_k, H_k))^2.
NAFF = 7
ROW_A, ROW_C, ROW_Z0 = slice(0, 3), slice(3, 6), 6  # rows of aff
ROW_B, ROW_D, ROW_Z1, ROW_H, ROW_ZLO, ROW_ZHI = slice(0, 3), slice(3, 6), 6, slice(7, 10), 10, 11  # rows of cst



@dataclass
class ReferencePlan:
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
    """Rows of the face table, from the same expressions as ``face_table`` (so bit-identical;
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


def face_table(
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
def row_spans(table: torch.Tensor, sel: P.FaceSelection, cfg: SoftRenderConfig) -> tuple[torch.Tensor, ...]:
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
    return _bounds_from_rows(td[0:3], td[NAFF : NAFF + 3], td[2 * NAFF : 2 * NAFF + 3], cfg)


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


def prepare_reference(
    pix: torch.Tensor,
    depth: torch.Tensor,
    faces: torch.Tensor,
    face_parts: torch.Tensor | None,
    size: tuple[int, int],
    cfg: SoftRenderConfig,
) -> tuple[torch.Tensor, ReferencePlan]:
    """Face table (26, K) of the rendered faces (differentiable in pix and depth) and the
    reference back end's plan (spans sorted by width and chunked)."""
    H, W = size
    B = pix.shape[0]
    table, sel = face_table(pix, depth, faces, size, cfg)
    kb = sel.batch
    with torch.no_grad():
        face, row, _, lo_j, width = row_spans(table, sel, cfg)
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
        plan = ReferencePlan(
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


def prepare_kernel(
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
    from everybody.render import soft_kernel as SK  # warp: optional (soft.kernel_unavailable checked it)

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
