"""Z-buffer kernels (warp) for ``everybody.render.hard``: the per-pixel work of ``rasterize``.

The PyTorch reference (``hard.rasterize(backend="torch")``) materialises every face-pixel pair
of the faces' boxes (about a dozen pair-sized float64 tensors) and resolves visibility with a
scatter-min over 64-bit keys (``hard.resolve_zbuffer``); on a full-resolution photo overlay
(the full mesh at about 1000 x 1200 pixels) that takes about half a second. Here one kernel
thread per face walks its box in registers. Three launches:

* ``_depth`` (per face): every covered pixel centre's depth, rounded to float32, into the
  z-buffer with an atomic minimum;
* the same kernel again (``_TIES``): every face whose rounded depth equals the z-buffer's at a
  pixel offers its index; the lowest wins (the reference's rule: equal depths go to the lower
  face index);
* ``_resolve`` (per pixel): the winner's perspective-correct barycentrics and depth.

The coverage test, the edge functions (evaluated from each edge's lower-id vertex, float64)
and the top-left rule are the reference's, computed from the same per-face tables
(``hard._edge_table``). A compiler may fuse a multiply and an add of an edge function into
one rounding, so a pixel centre within float64 rounding of an edge (about 1e-13 pixels) can
fall to the neighbouring face; a test bounds the pixels that differ from the reference.

On the CPU, warp runs a launch on one thread; the per-face launches are cut between images
(disjoint pixels) and the per-pixel one into row ranges, run on a pool of torch's thread count.
"""

# ruff: noqa: UP018 - in a warp kernel, ``x = float(0.0)`` declares a variable that loops and
# branches may reassign (a bare literal would be a constant)

from __future__ import annotations

import torch
import warp as wp

from everybody.render import warp_launch
from everybody.render.warp_launch import arr, even, launch

_DEPTH = wp.constant(0)
_TIES = wp.constant(1)
NO_FACE = 2**31 - 1  # the face buffer's background value (int32)
_NO_FACE = wp.constant(NO_FACE)


@wp.func
def _edge_value(et: wp.array2d(dtype=wp.float64), k: int, e: int, qx: wp.float64, qy: wp.float64) -> wp.float64:
    """The oriented edge function of edge ``e`` of face ``k`` at (qx, qy): > 0 inside."""
    o = e * 5
    ax = et[k, o + 0]
    ay = et[k, o + 1]
    dx = et[k, o + 2]
    dy = et[k, o + 3]
    m = et[k, o + 4]
    return (dx * (qy - ay) - dy * (qx - ax)) * m


@wp.func
def _covers(s: wp.float64, owns: int) -> bool:
    return s > wp.float64(0.0) or (s == wp.float64(0.0) and owns != 0)


@wp.func
def _depth_at(s0: wp.float64, s1: wp.float64, s2: wp.float64, z0: wp.float64, z1: wp.float64, z2: wp.float64):
    """Perspective-correct depth at a covered pixel from its edge values (reference order)."""
    tot = s0 + s1 + s2
    w0 = (s1 / tot) / z0
    w1 = (s2 / tot) / z1
    w2 = (s0 / tot) / z2
    return wp.float64(1.0) / (w0 + w1 + w2)


@wp.kernel
def _faces(
    et: wp.array2d(dtype=wp.float64),
    own: wp.array2d(dtype=wp.int32),
    kz: wp.array2d(dtype=wp.float64),
    x0: wp.array(dtype=wp.int64),
    y0: wp.array(dtype=wp.int64),
    nx: wp.array(dtype=wp.int64),
    ny: wp.array(dtype=wp.int64),
    batch: wp.array(dtype=wp.int64),
    W: int,
    HW: int,
    mode: int,
    zbuf: wp.array(dtype=wp.float32),
    fbuf: wp.array(dtype=wp.int32),
    first: int,
):
    k = wp.tid() + first
    bx = int(x0[k])
    by = int(y0[k])
    base = int(batch[k]) * HW
    z0 = kz[k, 0]
    z1 = kz[k, 1]
    z2 = kz[k, 2]
    o0 = own[k, 0]
    o1 = own[k, 1]
    o2 = own[k, 2]
    for r in range(int(ny[k])):
        row = by + r
        qy = wp.float64(row) + wp.float64(0.5)
        for c in range(int(nx[k])):
            col = bx + c
            qx = wp.float64(col) + wp.float64(0.5)
            s0 = _edge_value(et, k, 0, qx, qy)
            s1 = _edge_value(et, k, 1, qx, qy)
            s2 = _edge_value(et, k, 2, qx, qy)
            if _covers(s0, o0) and _covers(s1, o1) and _covers(s2, o2):
                z = wp.float32(_depth_at(s0, s1, s2, z0, z1, z2))
                p = base + row * W + col
                if mode == _DEPTH:
                    wp.atomic_min(zbuf, p, z)
                elif z == zbuf[p]:
                    wp.atomic_min(fbuf, p, k)


@wp.kernel
def _resolve(
    et: wp.array2d(dtype=wp.float64),
    kz: wp.array2d(dtype=wp.float64),
    fbuf: wp.array(dtype=wp.int32),
    W: int,
    HW: int,
    bary: wp.array2d(dtype=wp.float64),
    first: int,
):
    p = wp.tid() + first
    k = fbuf[p]
    if k == _NO_FACE:
        return
    q = p % HW
    qy = wp.float64(q // W) + wp.float64(0.5)
    qx = wp.float64(q % W) + wp.float64(0.5)
    s0 = _edge_value(et, k, 0, qx, qy)
    s1 = _edge_value(et, k, 1, qx, qy)
    s2 = _edge_value(et, k, 2, qx, qy)
    tot = s0 + s1 + s2
    w0 = (s1 / tot) / kz[k, 0]
    w1 = (s2 / tot) / kz[k, 1]
    w2 = (s0 / tot) / kz[k, 2]
    wsum = w0 + w1 + w2
    bary[p, 0] = w0 / wsum
    bary[p, 1] = w1 / wsum
    bary[p, 2] = w2 / wsum


def load(device: str = "cpu") -> None:
    """Compile (first time on this machine) or load (from the kernel cache) the module."""
    warp_launch.load(__name__, device)


def zbuffer(
    etab: torch.Tensor,
    eown: torch.Tensor,
    kz: torch.Tensor,
    x0: torch.Tensor,
    y0: torch.Tensor,
    nx: torch.Tensor,
    ny: torch.Tensor,
    batch: torch.Tensor,
    shape: tuple[int, int, int],
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Visible face per pixel of the selected faces (``hard.rasterize``'s inner loop).

    etab (K, 3, 5) float64 and eown (K, 3) bool: ``hard._edge_table``; kz (K, 3) float64 vertex
    depths; x0, y0, nx, ny, batch (K,) long: the faces' pixel boxes and images (ascending
    ``batch``). shape: (B, H, W). Returns the winning selected-face index per pixel (B*H*W,)
    int32 (``NO_FACE`` on background), barycentrics (B*H*W, 3) float64 (0 on background) and
    the float32 z-buffer (B*H*W,) (inf on background).
    """
    B, H, W = shape
    dev = etab.device
    K = etab.shape[0]
    load(warp_launch.device_name(etab))
    zbuf = torch.full((B * H * W,), float("inf"), dtype=torch.float32, device=dev)
    fbuf = torch.full((B * H * W,), NO_FACE, dtype=torch.int32, device=dev)
    bary = torch.zeros(B * H * W, 3, dtype=torch.float64, device=dev)
    if K == 0:
        return fbuf, bary, zbuf
    i64 = wp.int64
    args = [arr(etab.reshape(K, 15).contiguous()), arr(eown.to(torch.int32).contiguous()), arr(kz.contiguous()),
            arr(x0, i64), arr(y0, i64), arr(nx, i64), arr(ny, i64), arr(batch, i64), W, H * W]  # fmt: skip
    threads = torch.get_num_threads()
    face_ranges = pixel_ranges = None
    if dev.type == "cpu" and threads > 1:
        starts = torch.searchsorted(batch, torch.arange(B + 1, device=dev)).tolist()  # images' first faces
        per = [(starts[b], starts[b + 1] - starts[b]) for b in range(B) if starts[b + 1] > starts[b]]
        face_ranges = _group(per, threads)
        pixel_ranges = even(B * H * W, threads)
    for mode in (_DEPTH, _TIES):
        launch(_faces, K, [*args, mode, arr(zbuf), arr(fbuf)], dev, face_ranges)
    launch(_resolve, B * H * W, [args[0], args[2], arr(fbuf), W, H * W, arr(bary)], dev, pixel_ranges)
    return fbuf, bary, zbuf


def _group(per_image: list[tuple[int, int]], parts: int) -> list[tuple[int, int]] | None:
    """Cut runs of whole images' faces into about ``parts`` contiguous ranges (disjoint pixels)."""
    if len(per_image) < 2:
        return None
    total = sum(n for _, n in per_image)
    out, start, count = [], per_image[0][0], 0
    for first, n in per_image:
        if count and count + n > total / parts:
            out.append((start, count))
            start, count = first, 0
        count += n
    out.append((start, count))
    return out if len(out) > 1 else None


__all__ = ["NO_FACE", "load", "zbuffer"]
