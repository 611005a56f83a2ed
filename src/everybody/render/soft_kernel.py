"""Fused soft-mask kernels (warp): the per-pair work of ``everybody.render.soft`` in registers.

The PyTorch reference (``soft_reference.SoftRaster``) evaluates chunks of face-pixel pairs with about
40 element-wise passes over pair-sized tensors forward and as many backward, and builds the
26-row face table with some 60 small autograd ops; it is bound by memory traffic and, for
small batches, by per-op overhead. Here one kernel thread per face does it all, and only
per-pixel sums touch memory. Forward, four launches (five with a small gamma):

* ``_table_fwd``: the face table (``soft_table.face_table``'s layout) from the face vertices;
* ``_classify``: each face's row spans (the columns of each box row; stored, (2, R)), and per
  pixel the parts whose spans reach it and whether some face covers it for sure (``SOLID``:
  inside the face, each silhouette edge's line > 4.2 sqrt(sigma) away, so x > 17.6 and
  S = 1 - exp(sum log(1 - D)) rounds to 1 in float32). A SOLID pixel reached by one part
  only is *trivial*: its masks are that part's one-hot exactly as the reference computes
  them (to 6e-8), and its gradients vanish (to 2.3e-8 of dLoss/dS), so its pairs are
  skipped; 55-70 % of the pairs on Anny's coarse mesh;
* ``_fwd_faces``: every other pair, accumulating sum log(1 - D) and the depth-softmax
  weights exp(log D + zeta / gamma - offset) in dense per-pixel buffers (B * H * W and
  B * 6 * H * W; atomics on CUDA, plain adds on the CPU where warp runs a launch serially);
* ``_finish``: the masks (or the silhouette), over the box of pixels that any face reaches,
  written over the weight buffer.

Backward: ``_bwd_pixels`` forms the per-pixel factors of the chain rule (dLoss/dS and the
softmax's normalisers), ``_bwd_faces`` recomputes each face's pairs and sums the gradients of
its 26 table entries in registers, ``_table_bwd`` takes them back to the face's vertices and
inverse depths (hand-written adjoints; torch's autograd does the rest: the gather from the
vertices, the per-image depth normaliser). Nothing pair-sized is ever stored.

Same pairs as the reference: the span bounds come from ``soft_table._bounds_from_rows`` (torch, the
same function the reference uses) and each row's first and last column are rounded as the
reference's ``torch.addcmul`` rounds them (once: a fused multiply-add on AVX2/AVX512 CPUs and
on CUDA; ``_fma``), so the kernels enumerate exactly the reference's pairs (a test checks it
row by row; on a CPU where torch's addcmul were not fused, a row end could differ where the
bound falls within a rounding of an integer, changing a pair with D ~ eps). The depth
softmax amplifies the rounding of a pair's inverse depth 1 / gamma times (100), so that too is
copied exactly: the depth plane's table rows come from torch (``soft_table._edge_rows``) and each
pair's log-weight is rounded as the reference rounds it (``_log_weight``). What differs is
summation order and some algebra (log(1 - D) and D, the edge distances): masks agree to ~2e-6
and gradients to ~5e-6 in norm, as close to a float64 evaluation as the float32 reference is.
float32 only (float64, e.g. for gradcheck, uses the reference).

On the CPU warp runs a launch on one thread; launches whose threads write disjoint memory
(faces cut between images, rows of the pixel box, per-face tables) are split over a pool of
``torch.get_num_threads()`` Python threads (warp releases the GIL while a kernel runs), with
bit-identical results.

Why warp: it is already installed (a dependency of ``anny``), needs no system compiler and no
CUDA toolkit at install time (it JIT-compiles with its bundled Clang for the CPU and NVRTC for
CUDA), runs the same kernels on CUDA tensors, and caches the compiled module on disk
(``warp.config.kernel_cache_dir``, ``WARP_CACHE_PATH``): the first use on a machine compiles
this module once (a few seconds), later processes load it in milliseconds. numba would add a
dependency and a separate CUDA path; ``torch.compile`` did not fuse the backward and recompiles
per process (README, "Speed"). Forward and backward are written by hand (not with warp's
automatic differentiation): the backward recomputes each pair instead of taping it.

One module for one algorithm (about 1200 lines, over the project's 500): warp compiles a
Python module's functions and kernels as one unit, cached and loaded as one (``load``, which
``soft.kernel_unavailable`` calls once per device), and the forward and backward kernels share
the ``wp.func`` helpers that round every pair as the reference does (``_fma``, ``_log_weight``,
``_col_lo``, ``_col_hi``); split into forward, backward and launch modules, a change to one
helper would have to stay in step across three compiled modules.
"""

# ruff: noqa: UP018 - in a warp kernel, ``x = float(0.0)`` declares a variable that loops and
# branches may reassign (a bare literal would be a constant)

from __future__ import annotations

import torch
import warp as wp

from everybody.body.parts import NUM_PARTS
from everybody.render import warp_launch
from everybody.render.warp_launch import arr, device_name, even, launch

# what a launch of ``_fwd_faces`` accumulates: the silhouette only; parts with a fixed exp
# offset; parts with the per-pixel maximum of log w (pass 1: the maximum, pass 2: the weights)
MODE_SIL = wp.constant(0)
MODE_ONE_PASS = wp.constant(1)
MODE_MAX = wp.constant(2)
MODE_SECOND = wp.constant(3)
_PLANE_AREA = wp.constant(1e-2)  # soft_table._PLANE_AREA
_TINY = float(torch.finfo(torch.float32).tiny)

# our own adjoints: no warp backward code is generated (halves the compile time)
wp.set_module_options({"enable_backward": False, "optimization_level": 3})


@wp.func
def _log1p(y: float) -> float:
    """log(1 + y) for y >= 0, accurate for small y."""
    u = 1.0 + y
    if u == 1.0:
        return y
    return wp.log(u) * y / (u - 1.0)


@wp.func
def _one_minus_exp(t: float) -> float:
    """-expm1(t) = 1 - exp(t) for t <= 0, accurate for small |t|."""
    u = wp.exp(t)
    if u < 0.5:
        return 1.0 - u
    if u == 1.0:
        return -t
    return (1.0 - u) * t / wp.log(u)


_X_FLAT = wp.constant(20.0)  # x >= 20: log1p(exp(-x)) < 2.1e-9, so D = 1 and log(1 - D) = -x


@wp.func
def _fma(a: float, b: float, v: float) -> float:
    """a + b v rounded once, as torch's addcmul (a fused multiply-add): b v is exact in float64
    and the sum is rounded to float64, then to float32 (a double rounding can differ from the
    single one only when the float64 sum falls exactly halfway between two float32 numbers)."""
    return wp.float32(wp.float64(a) + wp.float64(b) * wp.float64(v))


@wp.func
def _log_weight(l1: float, x: float, zr: float, z1: float, ul: float, zlo: float, zhi: float, inv_g: float) -> float:
    """log D + zeta / gamma of a pair, rounded as the reference rounds it: the depth plane
    at the span's ``ul``-th column centre (an addcmul), clamped to the face's range, times
    1 / gamma added to log D = log(1 - D) + x (an add with alpha: one rounding). The weight's
    exponent amplifies the plane's rounding by 1 / gamma (100), so it is copied exactly."""
    zc = wp.clamp(_fma(zr, z1, ul), zlo, zhi)
    return _fma(l1 + x, zc, inv_g)


@wp.func
def _col_lo(q: wp.array2d(dtype=float), f: int, v: float) -> float:
    """First column of a box row, as ``soft_table.row_spans`` computes it (bit for bit)."""
    t = wp.max(wp.max(_fma(q[0, f], q[3, f], v), _fma(q[1, f], q[4, f], v)), _fma(q[2, f], q[5, f], v))
    return wp.max(wp.ceil(wp.clamp(t, -1.0, 1.0e6)), 0.0)


@wp.func
def _col_hi(q: wp.array2d(dtype=float), f: int, v: float, lim: float) -> float:
    """Last column of a box row, as ``soft_table.row_spans`` computes it (bit for bit)."""
    t = wp.min(wp.min(_fma(q[0, f], q[3, f], v), _fma(q[1, f], q[4, f], v)), _fma(q[2, f], q[5, f], v))
    return wp.min(wp.floor(wp.clamp(t, -1.0, 1.0e6)), lim - 1.0)


SOLID = wp.constant(64)  # pmask bit: some face covers the pixel with x > 17.6 (S == 1 in float32)
PARTS = wp.constant(63)  # pmask bits 0..5: the parts of the faces whose spans reach the pixel
_SQRT_X_SOLID = wp.constant(4.2)  # silhouette edges' lines this far (in sqrt(sigma)): x > 17.6, S = 1


@wp.func
def _trivial(pm: int) -> bool:
    """A pixel covered for sure (S = 1 in float32) whose pairs all belong to one part: its
    masks are that part's one-hot and its gradients vanish (to ~1e-8), so its pairs are skipped."""
    parts = pm & PARTS
    return (pm & SOLID) != 0 and (parts & (parts - 1)) == 0


@wp.kernel
def _table_fwd(
    xy: wp.array2d(dtype=float),
    zeta: wp.array2d(dtype=float),
    fx0: wp.array(dtype=wp.int64),
    fy0: wp.array(dtype=wp.int64),
    sgn: wp.array(dtype=float),
    rs: float,
    plane: wp.array2d(dtype=float),
    table: wp.array2d(dtype=float),
    first: int,
):
    """The face table of ``soft_table.face_table`` (26 rows, layout in soft_table.py), one thread per
    face; the depth plane's rows (6, 13, 20) are torch's, bit-identical to the reference's."""
    f = wp.tid() + first
    ox = float(fx0[f])
    oy = float(fy0[f])
    px0 = xy[f, 0] - ox
    py0 = xy[f, 1] - oy
    px1 = xy[f, 2] - ox
    py1 = xy[f, 3] - oy
    px2 = xy[f, 4] - ox
    py2 = xy[f, 5] - oy
    ex0 = px1 - px0
    ex1 = px2 - px1
    ex2 = px0 - px2
    ey0 = py1 - py0
    ey1 = py2 - py1
    ey2 = py0 - py2
    l0 = wp.sqrt(ex0 * ex0 + ey0 * ey0)
    l1 = wp.sqrt(ex1 * ex1 + ey1 * ey1)
    l2 = wp.sqrt(ex2 * ex2 + ey2 * ey2)
    s = sgn[f]
    h0 = ey0 * px0 - ex0 * py0
    h1 = ey1 * px1 - ex1 * py1
    h2 = ey2 * px2 - ex2 * py2
    si0 = rs / l0
    si1 = rs / l1
    si2 = rs / l2
    sl0 = s * si0
    sl1 = s * si1
    sl2 = s * si2
    z0 = zeta[f, 0]
    z1 = zeta[f, 1]
    z2 = zeta[f, 2]
    # the depth range (the plane, rows 6, 13 and 20, comes from torch: ``plane``)
    table[0, f] = ex0 * sl0
    table[1, f] = ex1 * sl1
    table[2, f] = ex2 * sl2
    table[3, f] = ey0 * si0
    table[4, f] = ey1 * si1
    table[5, f] = ey2 * si2
    table[6, f] = plane[0, f]
    table[7, f] = h0 * sl0
    table[8, f] = h1 * sl1
    table[9, f] = h2 * sl2
    table[10, f] = -(ey0 * py0 + ex0 * px0) * si0 - 0.5 * rs * l0
    table[11, f] = -(ey1 * py1 + ex1 * px1) * si1 - 0.5 * rs * l1
    table[12, f] = -(ey2 * py2 + ex2 * px2) * si2 - 0.5 * rs * l2
    table[13, f] = plane[1, f]
    table[14, f] = -ey0 * sl0
    table[15, f] = -ey1 * sl1
    table[16, f] = -ey2 * sl2
    table[17, f] = ex0 * si0
    table[18, f] = ex1 * si1
    table[19, f] = ex2 * si2
    table[20, f] = plane[2, f]
    table[21, f] = 0.5 * rs * l0
    table[22, f] = 0.5 * rs * l1
    table[23, f] = 0.5 * rs * l2
    table[24, f] = wp.min(z0, wp.min(z1, z2))
    table[25, f] = wp.max(z0, wp.max(z1, z2))


@wp.func
def _edge_adjoint(
    g0: float, g3: float, g7: float, g10: float, g14: float, g17: float, g21: float,
    ex: float, ey: float, px: float, py: float, ell: float, s: float, rs: float,
):  # fmt: skip
    """Gradients (d ex, d ey, d px, d py) of one edge's seven table rows
    (ex sl, ey si, h sl, -m si - rs ell / 2, -ey sl, ex si, rs ell / 2) with si = rs / ell,
    sl = s si, h = ey px - ex py, m = ey py + ex px."""
    si = rs / ell
    sl = s * si
    h = ey * px - ex * py
    m = ey * py + ex * px
    dsi = g3 * ey - g10 * m + g17 * ex + s * (g0 * ex + g7 * h - g14 * ey)
    dell = 0.5 * rs * (g21 - g10) - dsi * si / ell
    dex = g0 * sl + g17 * si + dell * ex / ell
    dey = g3 * si - g14 * sl + dell * ey / ell
    dh = g7 * sl
    dm = -g10 * si
    dex = dex - dh * py + dm * px
    dey = dey + dh * px + dm * py
    dpx = dh * ey + dm * ex
    dpy = -dh * ex + dm * ey
    return dex, dey, dpx, dpy


@wp.kernel
def _table_bwd(
    xy: wp.array2d(dtype=float),
    zeta: wp.array2d(dtype=float),
    fx0: wp.array(dtype=wp.int64),
    fy0: wp.array(dtype=wp.int64),
    sgn: wp.array(dtype=float),
    rs: float,
    gt: wp.array2d(dtype=float),
    dxy: wp.array2d(dtype=float),
    dzeta: wp.array2d(dtype=float),
    first: int,
):
    """The table's gradients (26, K) -> the faces' vertex positions (K, 6) and zeta (K, 3)."""
    f = wp.tid() + first
    ox = float(fx0[f])
    oy = float(fy0[f])
    px0 = xy[f, 0] - ox
    py0 = xy[f, 1] - oy
    px1 = xy[f, 2] - ox
    py1 = xy[f, 3] - oy
    px2 = xy[f, 4] - ox
    py2 = xy[f, 5] - oy
    ex0 = px1 - px0
    ex1 = px2 - px1
    ex2 = px0 - px2
    ey0 = py1 - py0
    ey1 = py2 - py1
    ey2 = py0 - py2
    l0 = wp.sqrt(ex0 * ex0 + ey0 * ey0)
    l1 = wp.sqrt(ex1 * ex1 + ey1 * ey1)
    l2 = wp.sqrt(ex2 * ex2 + ey2 * ey2)
    s = sgn[f]
    dex0, dey0, dpx0, dpy0 = _edge_adjoint(
        gt[0, f], gt[3, f], gt[7, f], gt[10, f], gt[14, f], gt[17, f], gt[21, f], ex0, ey0, px0, py0, l0, s, rs
    )
    dex1, dey1, dpx1, dpy1 = _edge_adjoint(
        gt[1, f], gt[4, f], gt[8, f], gt[11, f], gt[15, f], gt[18, f], gt[22, f], ex1, ey1, px1, py1, l1, s, rs
    )
    dex2, dey2, dpx2, dpy2 = _edge_adjoint(
        gt[2, f], gt[5, f], gt[9, f], gt[12, f], gt[16, f], gt[19, f], gt[23, f], ex2, ey2, px2, py2, l2, s, rs
    )
    # the depth plane: rows 6, 13, 20 = (sum ex zr, sum h zr, -sum ey zr) / a2
    z0 = zeta[f, 0]
    z1 = zeta[f, 1]
    z2 = zeta[f, 2]
    a2r = ex0 * (-ey2) + ey0 * ex2
    a2 = a2r
    if wp.abs(a2r) < _PLANE_AREA:
        a2 = _PLANE_AREA * s
    h0 = ey0 * px0 - ex0 * py0
    h1 = ey1 * px1 - ex1 * py1
    h2 = ey2 * px2 - ex2 * py2
    g6 = gt[6, f]
    g13 = gt[13, f]
    g20 = gt[20, f]
    dzs = g6 / a2
    dzo = g13 / a2
    dzc = -g20 / a2
    zs = ex0 * z2 + ex1 * z0 + ex2 * z1
    zo = h0 * z2 + h1 * z0 + h2 * z1
    zc = ey0 * z2 + ey1 * z0 + ey2 * z1
    dex0 = dex0 + dzs * z2
    dex1 = dex1 + dzs * z0
    dex2 = dex2 + dzs * z1
    dey0 = dey0 + dzc * z2
    dey1 = dey1 + dzc * z0
    dey2 = dey2 + dzc * z1
    # h_k = ey_k px_k - ex_k py_k
    dh0 = dzo * z2
    dh1 = dzo * z0
    dh2 = dzo * z1
    dey0 = dey0 + dh0 * px0
    dey1 = dey1 + dh1 * px1
    dey2 = dey2 + dh2 * px2
    dex0 = dex0 - dh0 * py0
    dex1 = dex1 - dh1 * py1
    dex2 = dex2 - dh2 * py2
    dpx0 = dpx0 + dh0 * ey0
    dpx1 = dpx1 + dh1 * ey1
    dpx2 = dpx2 + dh2 * ey2
    dpy0 = dpy0 - dh0 * ex0
    dpy1 = dpy1 - dh1 * ex1
    dpy2 = dpy2 - dh2 * ex2
    if wp.abs(a2r) >= _PLANE_AREA:
        da2 = -(dzs * zs + dzo * zo + dzc * zc) / a2
        dex0 = dex0 - da2 * ey2
        dey2 = dey2 - da2 * ex0
        dey0 = dey0 + da2 * ex2
        dex2 = dex2 + da2 * ey0
    # zr = (z2, z0, z1)
    dz2 = dzs * ex0 + dzo * h0 + dzc * ey0
    dz0 = dzs * ex1 + dzo * h1 + dzc * ey1
    dz1 = dzs * ex2 + dzo * h2 + dzc * ey2
    # rows 24, 25: min and max of zeta, the gradient shared by equal values (as torch's)
    zmin = wp.min(z0, wp.min(z1, z2))
    zmax = wp.max(z0, wp.max(z1, z2))
    nmin = float(0.0)
    nmax = float(0.0)
    if z0 == zmin:
        nmin = nmin + 1.0
    if z1 == zmin:
        nmin = nmin + 1.0
    if z2 == zmin:
        nmin = nmin + 1.0
    if z0 == zmax:
        nmax = nmax + 1.0
    if z1 == zmax:
        nmax = nmax + 1.0
    if z2 == zmax:
        nmax = nmax + 1.0
    gmin = gt[24, f] / nmin
    gmax = gt[25, f] / nmax
    if z0 == zmin:
        dz0 = dz0 + gmin
    if z1 == zmin:
        dz1 = dz1 + gmin
    if z2 == zmin:
        dz2 = dz2 + gmin
    if z0 == zmax:
        dz0 = dz0 + gmax
    if z1 == zmax:
        dz1 = dz1 + gmax
    if z2 == zmax:
        dz2 = dz2 + gmax
    dzeta[f, 0] = dz0
    dzeta[f, 1] = dz1
    dzeta[f, 2] = dz2
    # e_k = p_{k+1} - p_k
    dxy[f, 0] = dpx0 - dex0 + dex2
    dxy[f, 1] = dpy0 - dey0 + dey2
    dxy[f, 2] = dpx1 - dex1 + dex0
    dxy[f, 3] = dpy1 - dey1 + dey0
    dxy[f, 4] = dpx2 - dex2 + dex1
    dxy[f, 5] = dpy2 - dey2 + dey1


@wp.func
def _inside(a: float, b: float, t: float, ulo: float, uhi: float):
    """Narrow (ulo, uhi) to the u with a + b u > t + 1e-3 (the margin absorbs rounding: the
    pixels kept have N_k > t for the other kernels' own evaluation of N_k)."""
    c = t + 1.0e-3 - a
    if b > 0.0:
        ulo = wp.max(ulo, c / b + 1.0e-4)
    elif b < 0.0:
        uhi = wp.min(uhi, c / b - 1.0e-4)
    elif c >= 0.0:
        uhi = float(-1.0e9)
    return ulo, uhi


@wp.kernel
def _classify(
    table: wp.array2d(dtype=float),
    qlo: wp.array2d(dtype=float),
    qhi: wp.array2d(dtype=float),
    fx0: wp.array(dtype=wp.int64),
    fy0: wp.array(dtype=wp.int64),
    fnx: wp.array(dtype=wp.int64),
    fny: wp.array(dtype=wp.int64),
    fbatch: wp.array(dtype=wp.int64),
    fpart: wp.array(dtype=wp.int64),
    pen: wp.array2d(dtype=float),
    has_pen: int,
    mode: int,
    W: int,
    HW: int,
    roff: wp.array(dtype=wp.int64),
    span_lo: wp.array(dtype=wp.int32),
    span_hi: wp.array(dtype=wp.int32),
    pmask: wp.array(dtype=wp.int32),
    first: int,
):
    """One thread per face: its row spans (kept for the other passes), the parts reaching
    each of their pixels, and the pixels deep inside it (``SOLID``: every silhouette edge's
    line more than 4.2 sqrt(sigma) away, so x > 17.6, 1 - S < 2.3e-8 and S = 1 in float32)."""
    f = wp.tid() + first
    b = int(fbatch[f])
    lim = float(fnx[f])
    ny = int(fny[f])
    r0 = int(roff[f])
    pbase = b * HW + int(fy0[f]) * W + int(fx0[f])
    bit = 1
    if mode != MODE_SIL:
        bit = 1 << int(fpart[f])
    # inside: N_k > 0 on a merged (internal) edge, N_k > 4.2 on a silhouette edge
    t0 = _SQRT_X_SOLID
    t1 = _SQRT_X_SOLID
    t2 = _SQRT_X_SOLID
    if has_pen != 0:
        if pen[0, f] > 0.0:
            t0 = 0.0
        if pen[1, f] > 0.0:
            t1 = 0.0
        if pen[2, f] > 0.0:
            t2 = 0.0
    sa0 = table[0, f]
    sa1 = table[1, f]
    sa2 = table[2, f]
    oa0 = table[7, f]
    oa1 = table[8, f]
    oa2 = table[9, f]
    b0 = table[14, f]
    b1 = table[15, f]
    b2 = table[16, f]
    r = int(0)
    while r < ny:
        v = float(r) + 0.5
        lo = int(_col_lo(qlo, f, v))
        hi = int(_col_hi(qhi, f, v, lim))
        span_lo[r0 + r] = lo
        span_hi[r0 + r] = hi
        # the columns u = j + 1/2 where every N_k = a_k + b_k u > t_k + margin
        ulo = float(-1.0e9)
        uhi = float(1.0e9)
        ulo, uhi = _inside(oa0 + sa0 * v, b0, t0, ulo, uhi)
        ulo, uhi = _inside(oa1 + sa1 * v, b1, t1, ulo, uhi)
        ulo, uhi = _inside(oa2 + sa2 * v, b2, t2, ulo, uhi)
        slo = wp.max(lo, int(wp.ceil(wp.max(ulo - 0.5, -1.0))))
        shi = wp.min(hi, int(wp.floor(wp.min(uhi - 0.5, 1.0e7))))
        if shi < slo:
            slo = hi + 1
            shi = hi
        prow = pbase + r * W
        j = int(lo)
        while j < slo:
            wp.atomic_or(pmask, prow + j, bit)
            j = j + 1
        while j <= shi:
            wp.atomic_or(pmask, prow + j, bit | SOLID)
            j = j + 1
        while j <= hi:
            wp.atomic_or(pmask, prow + j, bit)
            j = j + 1
        r = r + 1


@wp.func
def _exp_abs(x: float) -> float:
    """exp(-|x|), 0 once x >= _X_FLAT (then D = 1 and log(1 - D) = -x to float precision)."""
    if x >= _X_FLAT:
        return 0.0
    return wp.exp(-wp.abs(x))


@wp.func
def _tail(e: float) -> float:
    """log1p(e) for e = exp(-|x|) in [0, 1]."""
    if e < 1e-7:
        return e
    return _log1p(e)


@wp.kernel
def _fwd_faces(
    table: wp.array2d(dtype=float),
    qlo: wp.array2d(dtype=float),
    qhi: wp.array2d(dtype=float),
    fx0: wp.array(dtype=wp.int64),
    fy0: wp.array(dtype=wp.int64),
    fnx: wp.array(dtype=wp.int64),
    fny: wp.array(dtype=wp.int64),
    fbatch: wp.array(dtype=wp.int64),
    fpart: wp.array(dtype=wp.int64),
    pen: wp.array2d(dtype=float),
    has_pen: int,
    mode: int,
    W: int,
    HW: int,
    inv_g: float,
    offset: float,
    roff: wp.array(dtype=wp.int64),
    span_lo: wp.array(dtype=wp.int32),
    span_hi: wp.array(dtype=wp.int32),
    pmask: wp.array(dtype=wp.int32),
    logsum: wp.array(dtype=float),
    acc: wp.array(dtype=float),
    wmax: wp.array(dtype=float),
    first: int,
):
    """One thread per face: every pair of its row spans (the reference's pairs) except those
    at trivial pixels; at SOLID pixels (S = 1) only the depth-softmax weights are needed.

    Weights: exp(log D + zeta / gamma - offset), the exponent rounded as the reference's
    (``_log_weight``)."""
    f = wp.tid() + first
    b = int(fbatch[f])
    ny = int(fny[f])
    r0 = int(roff[f])
    pbase = b * HW + int(fy0[f]) * W + int(fx0[f])
    qshift = 0
    if mode != MODE_SIL:
        qshift = (5 * b + int(fpart[f])) * HW  # (b, part, row, col) in (B, 6, H, W)
    sa0 = table[0, f]
    sa1 = table[1, f]
    sa2 = table[2, f]
    sc0 = table[3, f]
    sc1 = table[4, f]
    sc2 = table[5, f]
    sz = table[6, f]
    oa0 = table[7, f]
    oa1 = table[8, f]
    oa2 = table[9, f]
    oc0 = table[10, f]
    oc1 = table[11, f]
    oc2 = table[12, f]
    oz = table[13, f]
    b0 = table[14, f]
    b1 = table[15, f]
    b2 = table[16, f]
    d0 = table[17, f]
    d1 = table[18, f]
    d2 = table[19, f]
    z1 = table[20, f]
    h0 = table[21, f]
    h1 = table[22, f]
    h2 = table[23, f]
    zlo = table[24, f]
    zhi = table[25, f]
    e0 = float(0.0)
    e1 = float(0.0)
    e2 = float(0.0)
    if has_pen != 0:
        e0 = pen[0, f]
        e1 = pen[1, f]
        e2 = pen[2, f]
    r = int(0)
    while r < ny:
        lo = span_lo[r0 + r]
        hi = span_hi[r0 + r]
        if hi < lo:
            r = r + 1
            continue
        v = float(r) + 0.5
        a0 = oa0 + sa0 * v
        a1 = oa1 + sa1 * v
        a2 = oa2 + sa2 * v
        c0 = oc0 + sc0 * v
        c1 = oc1 + sc1 * v
        c2 = oc2 + sc2 * v
        zr = _fma(_fma(oz, sz, v), z1, float(lo))  # as soft_reference._span_coef (the plane at column lo)
        prow = pbase + r * W
        j = int(lo)
        while j < hi + 1:
            p = prow + j
            pm = pmask[p]
            if _trivial(pm):
                j = j + 1
                continue
            u = float(j) + 0.5
            n0 = a0 + b0 * u
            n1 = a1 + b1 * u
            n2 = a2 + b2 * u
            t0 = c0 + d0 * u
            t1 = c1 + d1 * u
            t2 = c2 + d2 * u
            o0 = t0 - wp.clamp(t0, -h0, h0)
            o1 = t1 - wp.clamp(t1, -h1, h1)
            o2 = t2 - wp.clamp(t2, -h2, h2)
            q0s = o0 * o0 + n0 * n0
            q1s = o1 * o1 + n1 * n1
            q2s = o2 * o2 + n2 * n2
            nmin = wp.min(n0, wp.min(n1, n2))
            if nmin > 0.0:  # inside the face, merged internal edges are far away
                q0s = q0s + e0
                q1s = q1s + e1
                q2s = q2s + e2
            dmin = wp.min(q0s, wp.min(q1s, q2s))
            x = wp.copysign(dmin, nmin)
            l1 = -(wp.max(x, 0.0) + _tail(_exp_abs(x)))  # log(1 - D)
            if mode != MODE_SECOND and (pm & SOLID) == 0:  # S = 1 where SOLID
                wp.atomic_add(logsum, p, l1)
            if mode != MODE_SIL:
                lw = _log_weight(l1, x, zr, z1, float(j - lo) + 0.5, zlo, zhi, inv_g)
                if mode == MODE_ONE_PASS:
                    wp.atomic_add(acc, p + qshift, wp.exp(lw - offset))
                elif mode == MODE_MAX:
                    wp.atomic_max(wmax, p, lw)
                else:
                    wp.atomic_add(acc, p + qshift, wp.exp(lw - wmax[p]))
            j = j + 1
        r = r + 1


@wp.kernel
def _finish(
    pmask: wp.array(dtype=wp.int32),
    logsum: wp.array(dtype=float),
    acc: wp.array(dtype=float),
    inv_total: wp.array(dtype=float),
    with_parts: int,
    y0: int,
    x0: int,
    nh: int,
    nw: int,
    W: int,
    HW: int,
    tiny: float,
    first: int,
):
    """One thread per row of the box: the silhouette (over ``logsum``) or the part masks
    (over ``acc``: acc * S / sum(acc)); 1 for the part of a trivial pixel."""
    t = wp.tid() + first
    b = t // nh
    i = t - b * nh
    row = b * HW + (y0 + i) * W + x0
    qrow = row + 5 * b * HW
    j = int(0)
    while j < nw:
        p = row + j
        pm = pmask[p]
        if pm == 0:  # no pair
            j = j + 1
            continue
        sil = float(1.0)
        if (pm & SOLID) == 0:
            sil = _one_minus_exp(logsum[p])
        if with_parts == 0:
            logsum[p] = sil
            j = j + 1
            continue
        q = qrow + j
        if _trivial(pm):
            inv_total[p] = 0.0
            for k in range(6):
                if (pm & PARTS) == (1 << k):
                    acc[q + k * HW] = 1.0
            j = j + 1
            continue
        tot = acc[q]
        for k in range(1, 6):
            tot = tot + acc[q + k * HW]
        it = float(0.0)
        if tot > 0.0:
            it = 1.0 / wp.max(tot, tiny)
        inv_total[p] = it
        sc = sil * it
        for k in range(6):
            acc[q + k * HW] = acc[q + k * HW] * sc
        j = j + 1


@wp.kernel
def _bwd_pixels(
    pmask: wp.array(dtype=wp.int32),
    grad: wp.array(dtype=float),
    logsum: wp.array(dtype=float),
    probs: wp.array(dtype=float),
    inv_total: wp.array(dtype=float),
    with_parts: int,
    y0: int,
    x0: int,
    nh: int,
    nw: int,
    W: int,
    HW: int,
    gbar: wp.array(dtype=float),
    fac: wp.array(dtype=float),
    dlog: wp.array(dtype=float),
    first: int,
):
    """Per pixel of the box: dLoss/dS (gbar), S / sum(acc) (fac) and dLoss/d sum_j log(1 - D_j)
    (0 where S = 1: exp(sum_j log(1 - D_j)) < 2.3e-8 there)."""
    t = wp.tid() + first
    b = t // nh
    i = t - b * nh
    row = b * HW + (y0 + i) * W + x0
    qrow = row + 5 * b * HW
    j = int(0)
    while j < nw:
        p = row + j
        pm = pmask[p]
        if pm == 0 or _trivial(pm):  # no pair, or its pairs are skipped
            j = j + 1
            continue
        solid = (pm & SOLID) != 0
        if with_parts == 0:  # logsum holds the silhouette S = 1 - exp(sum_j log(1 - D_j))
            if solid:
                dlog[p] = 0.0
            else:
                dlog[p] = -grad[p] * (1.0 - logsum[p])
            j = j + 1
            continue
        q = qrow + j
        sil = float(1.0)
        ex = float(0.0)
        if not solid:
            ls = logsum[p]
            sil = _one_minus_exp(ls)
            ex = wp.exp(ls)
        gb = float(0.0)
        if sil > 0.0:
            s = float(0.0)
            for k in range(6):
                s = s + grad[q + k * HW] * probs[q + k * HW]
            gb = s / sil  # = sum_k g_k acc_k / sum(acc)
        gbar[p] = gb
        fac[p] = sil * inv_total[p]
        dlog[p] = -gb * ex
        j = j + 1


@wp.kernel
def _bwd_faces(
    table: wp.array2d(dtype=float),
    qlo: wp.array2d(dtype=float),
    qhi: wp.array2d(dtype=float),
    fx0: wp.array(dtype=wp.int64),
    fy0: wp.array(dtype=wp.int64),
    fnx: wp.array(dtype=wp.int64),
    fny: wp.array(dtype=wp.int64),
    fbatch: wp.array(dtype=wp.int64),
    fpart: wp.array(dtype=wp.int64),
    pen: wp.array2d(dtype=float),
    has_pen: int,
    mode: int,
    W: int,
    HW: int,
    inv_g: float,
    offset: float,
    roff: wp.array(dtype=wp.int64),
    span_lo: wp.array(dtype=wp.int32),
    span_hi: wp.array(dtype=wp.int32),
    pmask: wp.array(dtype=wp.int32),
    grad: wp.array(dtype=float),
    gbar: wp.array(dtype=float),
    fac: wp.array(dtype=float),
    dlog: wp.array(dtype=float),
    wmax: wp.array(dtype=float),
    gtable: wp.array2d(dtype=float),
    first: int,
):
    """One thread per face: recompute its pairs, sum the gradients of its 26 table entries."""
    f = wp.tid() + first
    b = int(fbatch[f])
    ny = int(fny[f])
    r0 = int(roff[f])
    pbase = b * HW + int(fy0[f]) * W + int(fx0[f])
    qshift = 0
    if mode != MODE_SIL:
        qshift = (5 * b + int(fpart[f])) * HW
    sa0 = table[0, f]
    sa1 = table[1, f]
    sa2 = table[2, f]
    sc0 = table[3, f]
    sc1 = table[4, f]
    sc2 = table[5, f]
    sz = table[6, f]
    oa0 = table[7, f]
    oa1 = table[8, f]
    oa2 = table[9, f]
    oc0 = table[10, f]
    oc1 = table[11, f]
    oc2 = table[12, f]
    oz = table[13, f]
    b0 = table[14, f]
    b1 = table[15, f]
    b2 = table[16, f]
    d0 = table[17, f]
    d1 = table[18, f]
    d2 = table[19, f]
    z1 = table[20, f]
    h0 = table[21, f]
    h1 = table[22, f]
    h2 = table[23, f]
    zlo = table[24, f]
    zhi = table[25, f]
    e0 = float(0.0)
    e1 = float(0.0)
    e2 = float(0.0)
    if has_pen != 0:
        e0 = pen[0, f]
        e1 = pen[1, f]
        e2 = pen[2, f]
    # gradients of the table entries (names as in the table layout, soft_table.py)
    g_sa0 = float(0.0)
    g_sa1 = float(0.0)
    g_sa2 = float(0.0)
    g_sc0 = float(0.0)
    g_sc1 = float(0.0)
    g_sc2 = float(0.0)
    g_sz = float(0.0)
    g_oa0 = float(0.0)
    g_oa1 = float(0.0)
    g_oa2 = float(0.0)
    g_oc0 = float(0.0)
    g_oc1 = float(0.0)
    g_oc2 = float(0.0)
    g_oz = float(0.0)
    g_b0 = float(0.0)
    g_b1 = float(0.0)
    g_b2 = float(0.0)
    g_d0 = float(0.0)
    g_d1 = float(0.0)
    g_d2 = float(0.0)
    g_z1 = float(0.0)
    g_h0 = float(0.0)
    g_h1 = float(0.0)
    g_h2 = float(0.0)
    g_zlo = float(0.0)
    g_zhi = float(0.0)
    r = int(0)
    while r < ny:
        lo = span_lo[r0 + r]
        hi = span_hi[r0 + r]
        if hi < lo:
            r = r + 1
            continue
        v = float(r) + 0.5
        a0 = oa0 + sa0 * v
        a1 = oa1 + sa1 * v
        a2 = oa2 + sa2 * v
        c0 = oc0 + sc0 * v
        c1 = oc1 + sc1 * v
        c2 = oc2 + sc2 * v
        zr = _fma(_fma(oz, sz, v), z1, float(lo))
        prow = pbase + r * W
        # this row's sums: plain (-> offset and slope * v) and u-weighted (-> the u coefficients)
        ra0 = float(0.0)
        ra1 = float(0.0)
        ra2 = float(0.0)
        rc0 = float(0.0)
        rc1 = float(0.0)
        rc2 = float(0.0)
        rz = float(0.0)
        j = int(lo)
        while j < hi + 1:
            p = prow + j
            if _trivial(pmask[p]):
                j = j + 1
                continue
            u = float(j) + 0.5
            n0 = a0 + b0 * u
            n1 = a1 + b1 * u
            n2 = a2 + b2 * u
            t0 = c0 + d0 * u
            t1 = c1 + d1 * u
            t2 = c2 + d2 * u
            o0 = t0 - wp.clamp(t0, -h0, h0)
            o1 = t1 - wp.clamp(t1, -h1, h1)
            o2 = t2 - wp.clamp(t2, -h2, h2)
            q0s = o0 * o0 + n0 * n0
            q1s = o1 * o1 + n1 * n1
            q2s = o2 * o2 + n2 * n2
            nmin = wp.min(n0, wp.min(n1, n2))
            if nmin > 0.0:
                q0s = q0s + e0
                q1s = q1s + e1
                q2s = q2s + e2
            dmin = wp.min(q0s, wp.min(q1s, q2s))
            x = wp.copysign(dmin, nmin)
            ea = _exp_abs(x)
            inv = 1.0 / (1.0 + ea)
            sx = inv  # D = sigmoid(x)
            sm = ea * inv  # 1 - D
            if x < 0.0:
                sx = ea * inv
                sm = inv
            gx = -dlog[p] * sx  # d/dx log(1 - D) = -D
            if mode != MODE_SIL:
                zp = _fma(zr, z1, float(j - lo) + 0.5)
                zc = wp.clamp(zp, zlo, zhi)
                lw = _log_weight(-(wp.max(x, 0.0) + _tail(ea)), x, zr, z1, float(j - lo) + 0.5, zlo, zhi, inv_g)
                wt = float(0.0)
                if mode == MODE_ONE_PASS:
                    wt = wp.exp(lw - offset)
                else:
                    wt = wp.exp(lw - wmax[p])
                he = fac[p] * (grad[p + qshift] - gbar[p]) * wt  # dLoss / d log w_j
                gx = gx + he * sm  # d/dx log D = 1 - D
                dz = he * inv_g
                if zp < zc:
                    g_zlo = g_zlo + dz
                elif zp > zc:
                    g_zhi = g_zhi + dz
                else:
                    rz = rz + dz
                    g_z1 = g_z1 + dz * u
            # x = sign(N_min) (N_k^2 + ov_k^2) on the nearest edge k (the first one on ties)
            gd = 2.0 * gx * wp.sign(x)
            if q0s == dmin:
                gn = gd * n0
                go = gd * o0
                ra0 = ra0 + gn
                g_b0 = g_b0 + gn * u
                rc0 = rc0 + go
                g_d0 = g_d0 + go * u
                g_h0 = g_h0 - go * wp.sign(o0)
            elif q1s == dmin:
                gn = gd * n1
                go = gd * o1
                ra1 = ra1 + gn
                g_b1 = g_b1 + gn * u
                rc1 = rc1 + go
                g_d1 = g_d1 + go * u
                g_h1 = g_h1 - go * wp.sign(o1)
            else:
                gn = gd * n2
                go = gd * o2
                ra2 = ra2 + gn
                g_b2 = g_b2 + gn * u
                rc2 = rc2 + go
                g_d2 = g_d2 + go * u
                g_h2 = g_h2 - go * wp.sign(o2)
            j = j + 1
        g_oa0 = g_oa0 + ra0
        g_oa1 = g_oa1 + ra1
        g_oa2 = g_oa2 + ra2
        g_oc0 = g_oc0 + rc0
        g_oc1 = g_oc1 + rc1
        g_oc2 = g_oc2 + rc2
        g_oz = g_oz + rz
        g_sa0 = g_sa0 + ra0 * v
        g_sa1 = g_sa1 + ra1 * v
        g_sa2 = g_sa2 + ra2 * v
        g_sc0 = g_sc0 + rc0 * v
        g_sc1 = g_sc1 + rc1 * v
        g_sc2 = g_sc2 + rc2 * v
        g_sz = g_sz + rz * v
        r = r + 1
    gtable[0, f] = g_sa0
    gtable[1, f] = g_sa1
    gtable[2, f] = g_sa2
    gtable[3, f] = g_sc0
    gtable[4, f] = g_sc1
    gtable[5, f] = g_sc2
    gtable[6, f] = g_sz
    gtable[7, f] = g_oa0
    gtable[8, f] = g_oa1
    gtable[9, f] = g_oa2
    gtable[10, f] = g_oc0
    gtable[11, f] = g_oc1
    gtable[12, f] = g_oc2
    gtable[13, f] = g_oz
    gtable[14, f] = g_b0
    gtable[15, f] = g_b1
    gtable[16, f] = g_b2
    gtable[17, f] = g_d0
    gtable[18, f] = g_d1
    gtable[19, f] = g_d2
    gtable[20, f] = g_z1
    gtable[21, f] = g_h0
    gtable[22, f] = g_h1
    gtable[23, f] = g_h2
    gtable[24, f] = g_zlo
    gtable[25, f] = g_zhi


# ----------------------------------------------------------------------------- torch side

def load(device: str = "cpu") -> None:
    """Compile (first time on this machine) or load (from the kernel cache) the module."""
    warp_launch.load(__name__, device)


class KernelPlan:
    """What the kernels need besides the vertices: the faces' boxes, signs, parts, merged
    edges, depth-plane rows and the column bounds of their rows (both computed by torch as
    the reference computes them, ``soft_table._edge_rows``) and the box of pixels any pair touches."""

    def __init__(self, sel, sgn, plane, q_lo, q_hi, part, pen, batch: int, size: tuple[int, int], rs: float):
        self.H, self.W = size
        self.sel = sel
        self.sgn = sgn.contiguous()
        self.plane = plane.contiguous()  # (3, K) the depth plane's table rows, from torch
        self.q_lo, self.q_hi = q_lo.contiguous(), q_hi.contiguous()
        self.part = part
        self.pen = pen
        self.batch = batch
        self.rs = float(rs)
        self.n_faces = int(sel.keep.numel())
        self.box = (0, 0, 0, 0)
        self.n_rows = 0
        self.roff = None
        if self.n_faces:
            ends = torch.cumsum(sel.ny, 0)
            self.roff = ends - sel.ny  # first row of each face among all faces' box rows
            lo = torch.stack([sel.y0.amin(), sel.x0.amin()])
            hi = torch.stack([(sel.y0 + sel.ny).amax(), (sel.x0 + sel.nx).amax(), ends[-1]])
            y0, x0, y1, x1, rows = torch.cat([lo, hi]).tolist()  # one synchronisation
            self.box = (int(y0), int(x0), int(y1 - y0), int(x1 - x0))  # the pixels any pair can touch
            self.n_rows = int(rows)
        self._split_faces()

    def _split_faces(self) -> None:
        """CPU only: thread ranges for concurrent launches. Faces are cut between images (two
        images never share a pixel), into at most torch.get_num_threads() groups of about
        equal face counts; face-independent and per-row kernels are cut evenly."""
        self.face_ranges = self.even_faces = self.row_ranges = None
        n = torch.get_num_threads()
        K = self.n_faces
        if self.sel.keep.device.type != "cpu" or n < 2 or K < _MIN_SPLIT:
            return
        self.even_faces = even(K, n)
        self.row_ranges = even(self.batch * self.box[2], n)
        if self.batch < 2:
            return
        starts = torch.searchsorted(self.sel.batch, torch.arange(self.batch, device=self.sel.batch.device)).tolist()
        cuts = [0]
        for i in range(1, n):  # the image start nearest to i K / n
            target = K * i // n
            best = min(starts, key=lambda st: abs(st - target))
            if cuts[-1] < best < K:
                cuts.append(best)
        cuts.append(K)
        self.face_ranges = [(a, b - a) for a, b in zip(cuts[:-1], cuts[1:], strict=True) if b > a]

    def face_args(self, dev: torch.device) -> list:
        sel = self.sel
        pen = self.pen
        has_pen = 1 if pen is not None else 0
        if pen is None:
            pen = torch.zeros(3, 1, dtype=torch.float32, device=dev)
        part = self.part if self.part is not None else torch.zeros(1, dtype=torch.long, device=dev)
        i64 = wp.int64
        return [
            arr(self.q_lo),
            arr(self.q_hi),
            arr(sel.x0, i64),
            arr(sel.y0, i64),
            arr(sel.nx, i64),
            arr(sel.ny, i64),
            arr(sel.batch, i64),
            arr(part, i64),
            arr(pen.contiguous()),
            has_pen,
        ]

    def table_args(self) -> list:
        return [arr(self.sel.x0, wp.int64), arr(self.sel.y0, wp.int64), arr(self.sgn), self.rs]

    def table_fwd_args(self) -> list:
        return [*self.table_args(), arr(self.plane)]


_MIN_SPLIT = 4096  # faces (or box rows) below which a CPU launch is not split


def classify(xy: torch.Tensor, zeta: torch.Tensor, plan: KernelPlan, with_parts: bool):
    """The face table (26, K), the row spans (2, R) int32 (first and last column of every box
    row, as ``soft_table.row_spans``) and the pixel classes (B * H * W,) int32: bits 0-5 the parts
    whose spans reach the pixel, bit 6 ``SOLID``."""
    dev = xy.device
    load(device_name(xy))
    K = plan.n_faces
    B, H, W = plan.batch, plan.H, plan.W
    table = torch.empty(26, K, dtype=torch.float32, device=dev)
    spans = torch.empty(2, max(plan.n_rows, 1), dtype=torch.int32, device=dev)
    pmask = torch.zeros(B * H * W if K else 1, dtype=torch.int32, device=dev)
    if K:
        xy = xy.detach().contiguous()
        zeta = zeta.detach().contiguous()
        launch(_table_fwd, K, [arr(xy), arr(zeta), *plan.table_fwd_args(), arr(table)], dev, plan.even_faces)
        mode = MODE_ONE_PASS if with_parts else MODE_SIL
        a_sp = [arr(plan.roff, wp.int64), arr(spans[0]), arr(spans[1])]
        launch(_classify, K, [arr(table), *plan.face_args(dev), mode, W, H * W, *a_sp, arr(pmask)], dev,
                plan.face_ranges)  # fmt: skip
    return table, spans, pmask


class SoftRasterKernel(torch.autograd.Function):
    """Face vertices (K, 6) and normalised inverse depths (K, 3) -> soft part masks
    (B, 6, H * W) or the soft silhouette (B, H * W); the model of ``soft_reference.SoftRaster``.

    The masks are written over the weight accumulator and saved for the backward pass (the
    weights' shares are the masks divided by the silhouette): modifying the returned tensor
    in place before ``backward()`` is an error (autograd checks it).
    """

    @staticmethod
    def forward(ctx, xy, zeta, plan: KernelPlan, gamma: float, with_parts: bool, one_pass: bool, offset: float):  # type: ignore[override]
        dev = xy.device
        load(device_name(xy))
        B, H, W = plan.batch, plan.H, plan.W
        HW = H * W
        xy = xy.detach().contiguous()
        zeta = zeta.detach().contiguous()
        K = plan.n_faces
        logsum = torch.zeros(B * HW, dtype=torch.float32, device=dev)
        inv_g = 1.0 / gamma
        dummy = torch.empty(1, dtype=torch.float32, device=dev)
        acc = torch.zeros(B * NUM_PARTS * HW, dtype=torch.float32, device=dev) if with_parts else dummy
        inv_total = torch.empty(B * HW, dtype=torch.float32, device=dev) if with_parts else dummy
        wmax = dummy
        if with_parts and not one_pass:
            wmax = torch.full((B * HW,), -float("inf"), dtype=torch.float32, device=dev)
        table, spans, pmask = classify(xy, zeta, plan, with_parts)
        if K:
            args = [arr(table), *plan.face_args(dev)]
            a_pm = arr(pmask)
            a_sp = [arr(plan.roff, wp.int64), arr(spans[0]), arr(spans[1])]
            a_log, a_acc, a_wmax = arr(logsum), arr(acc), arr(wmax)
            modes = [MODE_SIL] if not with_parts else ([MODE_ONE_PASS] if one_pass else [MODE_MAX, MODE_SECOND])
            for mode in modes:
                launch(_fwd_faces, K, [*args, mode, W, HW, inv_g, offset, *a_sp, a_pm, a_log, a_acc, a_wmax], dev,
                        plan.face_ranges)  # fmt: skip
            y0, x0, nh, nw = plan.box
            launch(_finish, B * nh,
                    [a_pm, a_log, a_acc, arr(inv_total), int(with_parts), y0, x0, nh, nw, W, HW, _TINY], dev,
                    plan.row_ranges)  # fmt: skip
        ctx.plan = plan
        ctx.cfg = (inv_g, with_parts, one_pass, offset)
        if with_parts:
            out = acc.view(B, NUM_PARTS, HW)
            ctx.save_for_backward(xy, zeta, table, spans, pmask, logsum, out, inv_total, wmax)
            return out
        ctx.save_for_backward(xy, zeta, table, spans, pmask, logsum, dummy, dummy, dummy)  # logsum: the silhouette
        return logsum.view(B, HW)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad: torch.Tensor):  # type: ignore[override]
        xy, zeta, table, spans, pmask, saved, probs, inv_total, wmax = ctx.saved_tensors
        plan: KernelPlan = ctx.plan
        inv_g, with_parts, one_pass, offset = ctx.cfg
        dev = xy.device
        K = plan.n_faces
        dxy = torch.zeros_like(xy)
        dzeta = torch.zeros_like(zeta)
        if not K:
            return dxy, dzeta, None, None, None, None, None
        B, H, W = plan.batch, plan.H, plan.W
        HW = H * W
        grad = grad.to(torch.float32).contiguous().view(-1)
        dlog = torch.empty(B * HW, dtype=torch.float32, device=dev)
        logsum = saved  # the log-sum with parts, else the silhouette written over it
        if with_parts:
            gbar = torch.empty(B * HW, dtype=torch.float32, device=dev)
            fac = torch.empty(B * HW, dtype=torch.float32, device=dev)
        else:
            gbar = fac = torch.empty(1, dtype=torch.float32, device=dev)
        a_pm, a_grad, a_gbar, a_fac, a_dlog = arr(pmask), arr(grad), arr(gbar), arr(fac), arr(dlog)
        y0, x0, nh, nw = plan.box
        launch(_bwd_pixels, B * nh,
                [a_pm, a_grad, arr(logsum), arr(probs.reshape(-1)), arr(inv_total), int(with_parts), y0, x0, nh, nw,
                 W, HW, a_gbar, a_fac, a_dlog], dev, plan.row_ranges)  # fmt: skip
        mode = MODE_SIL if not with_parts else (MODE_ONE_PASS if one_pass else MODE_SECOND)
        gtable = torch.empty_like(table)
        launch(_bwd_faces, K,
                [arr(table), *plan.face_args(dev), mode, W, HW, inv_g, offset,
                 arr(plan.roff, wp.int64), arr(spans[0]), arr(spans[1]),
                 a_pm, a_grad, a_gbar, a_fac, a_dlog, arr(wmax), arr(gtable)], dev, plan.face_ranges)  # fmt: skip
        launch(_table_bwd, K, [arr(xy), arr(zeta), *plan.table_args(), arr(gtable), arr(dxy), arr(dzeta)], dev,
                plan.even_faces)  # fmt: skip
        return dxy, dzeta, None, None, None, None, None
