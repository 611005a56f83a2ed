"""Exact z-buffer rasterisation at pixel centres (label maps for data and metrics).

Rules (all exact, evaluated in float64):

* Sampling: pixel ``(i, j)`` is sampled at its centre ``(x, y) = (j + 0.5, i + 0.5)``.
* Coverage: a pixel centre is covered by a face when it lies strictly inside the triangle,
  or exactly on an edge that the *top-left rule* gives to the face: with the face oriented
  so that its interior lies on the positive side of every edge function, an edge owns its
  points when it points up (``dy < 0``) or is horizontal and points right (``dy == 0, dx > 0``),
  i.e. the top and left edges, as in Direct3D. A pixel centre on an edge shared by two
  faces on opposite sides of it therefore belongs to exactly one of them. Edge functions of
  a shared edge are computed from its lower-index mesh vertex in both faces, so the two
  faces see exactly opposite values. Zero-area faces cover nothing.
* Depth: perspective-correct, ``1 / z = sum_i l_i / z_i`` with ``l`` the screen-space
  barycentrics; the returned barycentrics are the perspective-correct ones
  ``l_i z / z_i`` (they interpolate vertex attributes of the 3D surface).
* Visibility: the smallest depth wins, compared after rounding to float32; equal depths
  go to the lower face index.
* Faces with any vertex at depth <= ``near`` (behind or at the camera) are dropped;
  vertices far outside the image are clamped to +-``pairs.COORD_LIMIT`` px.
* Culling is off by default (two-sided); ``cull_backfaces=True`` drops faces that wind
  clockwise as seen in the image (front faces wind counter-clockwise on screen, as for
  outward counter-clockwise meshes such as Anny and SMPL under the OpenCV camera).

Backends: ``backend="torch"`` is the reference (face-pixel pairs as tensors, a scatter-min of
64-bit keys); ``"kernel"`` walks each face's box in a warp kernel (``hard_kernel``; 10-40x
faster on a photo-sized overlay), with the same rules up to float64 rounding on exact edges;
``"auto"`` (the default) takes the kernel where warp runs and the reference otherwise.
``hard_kernel`` is imported on first use: warp is an optional dependency.

``depth_keys`` and ``resolve_zbuffer`` are the visibility rule (the nearest float32 depth,
ties to the lower face index), shared with ``front.rasterize_front``, the float32 front-face
variant that the synthetic world renders with.
"""

from __future__ import annotations

import torch

from everybody.camera import NEAR_PLANE
from everybody.render import pairs as P

_KERNEL_ERROR: dict[str, str | None] = {}  # device -> why the kernel cannot run there (None: it can)

_FACE_BITS = 31  # face indices (into the batch-flat face list) live in the low bits of the z-buffer key


def _edge_table(xy: torch.Tensor, vid: torch.Tensor, area: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-face edge data (K, 3, 5) float64 and top-left ownership (K, 3) bool.

    For edge k (p_k -> p_{k+1}) the row holds (ax, ay, dx, dy, m): the edge's lower-id vertex
    a, its direction d to the other vertex, and m = +-1 such that the oriented edge function
    m * (dx (qy - ay) - dy (qx - ax)) is > 0 inside. Evaluating from the lower-id vertex makes
    a shared edge give bit-identical magnitudes in both faces.
    """
    sgn = torch.where(area > 0, 1.0, -1.0).to(torch.float64)
    rows, owns = [], []
    for k in range(3):
        i, j = k, (k + 1) % 3
        swap = vid[:, j] < vid[:, i]
        a = torch.where(swap[:, None], xy[:, j], xy[:, i])
        b = torch.where(swap[:, None], xy[:, i], xy[:, j])
        m = torch.where(swap, -sgn, sgn)
        rows.append(torch.stack([a[:, 0], a[:, 1], b[:, 0] - a[:, 0], b[:, 1] - a[:, 1], m], 1))
        d = (xy[:, j] - xy[:, i]) * sgn[:, None]  # direction of the edge of the positively oriented face
        owns.append((d[:, 1] < 0) | ((d[:, 1] == 0) & (d[:, 0] > 0)))
    return torch.stack(rows, 1), torch.stack(owns, 1)


def rasterize(
    pix: torch.Tensor,
    depth: torch.Tensor,
    faces: torch.Tensor,
    size: tuple[int, int],
    near: float = NEAR_PLANE,
    cull_backfaces: bool = False,
    chunk_pairs: int = 1 << 20,
    backend: str = "auto",
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Z-buffer rasterisation of a batch of meshes sharing one face list.

    pix: (B, N, 2) pixel positions; depth: (B, N) camera depth (> 0 in front); faces: (F, 3);
    size: (H, W); backend: "auto", "kernel" or "torch" (module docstring). Returns
    ``face_index`` (B, H, W) long (-1 = background), ``bary`` (B, H, W, 3) perspective-correct
    barycentrics (0 on background) and ``zbuf`` (B, H, W) depth (inf on background), in pix's
    dtype. Not differentiable.
    """
    if backend not in ("auto", "kernel", "torch"):
        raise ValueError(f"backend: expected 'auto', 'kernel' or 'torch', got {backend!r}")
    H, W = P.check_mesh_inputs(pix, depth, faces, size)
    B, F = pix.shape[0], faces.shape[0]
    dtype = pix.dtype
    check_face_slots(B, F)
    with torch.no_grad():
        pix64, depth64 = pix.detach().to(torch.float64), depth.detach().to(torch.float64)
        sel = P.select_faces(pix64, depth64, faces, (H, W), near, 0.0, cull_backfaces)
        kxy, kz = P.gather_faces(pix64, depth64, sel.vidx)
        kvid = sel.vidx - (sel.batch * pix.shape[1])[:, None]  # mesh vertex ids
        keep, kbatch = sel.keep, sel.batch
        kx0, ky0, knx, kny = sel.x0, sel.y0, sel.nx, sel.ny

        etab, eown = _edge_table(kxy, kvid, sel.area)
        if backend != "torch":
            why = kernel_unavailable(pix.device)
            if why is None:
                return _rasterize_kernel(etab, eown, kz, sel, (B, H, W), F, dtype)
            if backend == "kernel":
                raise RuntimeError(f"rasterize(backend='kernel'): {why}")
        results = []
        for f0, f1 in P.chunk_ranges(knx * kny, chunk_pairs):
            sl = slice(f0, f1)
            lf, row, col = P.enumerate_pairs(kx0[sl], ky0[sl], knx[sl], kny[sl])
            f = lf + f0
            qx = col.to(torch.float64) + 0.5
            qy = row.to(torch.float64) + 0.5
            et = etab.index_select(0, f)  # (P, 3, 5)
            ow = eown.index_select(0, f)
            s = (et[..., 2] * (qy[:, None] - et[..., 1]) - et[..., 3] * (qx[:, None] - et[..., 0])) * et[
                ..., 4
            ]
            inside = ((s > 0) | ((s == 0) & ow)).all(1)
            idx = torch.nonzero(inside).squeeze(1)
            s, f, row, col = (t.index_select(0, idx) for t in (s, f, row, col))
            pz = kz.index_select(0, f)
            tot = s[:, 0] + s[:, 1] + s[:, 2]
            lam = torch.stack([s[:, 1], s[:, 2], s[:, 0]], 1) / tot[:, None]  # vertex k+2 is opposite edge k
            w = lam / pz
            wsum = w[:, 0] + w[:, 1] + w[:, 2]
            z = 1.0 / wsum
            bary = w / wsum[:, None]
            z32 = z.to(torch.float32)
            key = depth_keys(z32, keep.index_select(0, f))
            pixel = kbatch.index_select(0, f) * (H * W) + row * W + col
            results.append((pixel, key, bary, z32))
        return resolve_zbuffer(results, (B, H, W), F, dtype, pix.device)


def check_face_slots(num_meshes: int, num_faces: int) -> None:
    """Raise ValueError when batch x faces exceeds the face slots of the z-buffer keys."""
    if num_meshes * num_faces >= 1 << _FACE_BITS:
        raise ValueError(
            f"faces: batch x faces = {num_meshes * num_faces} exceeds the z-buffer's {1 << _FACE_BITS} face slots"
        )


def depth_keys(z32: torch.Tensor, flat_face: torch.Tensor) -> torch.Tensor:
    """(P,) long z-buffer keys of face-pixel hits: the float32 depth's bits (positive floats
    order as their bits) above the batch-flat face index ``b * F + f``, so the smallest key is
    the nearest hit and equal depths go to the lower face index."""
    return (z32.view(torch.int32).to(torch.long) << _FACE_BITS) | flat_face


def resolve_zbuffer(
    hits: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]],
    shape: tuple[int, int, int],
    F: int,
    dtype: torch.dtype,
    device: torch.device,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The visible hit per pixel: a scatter-min of ``depth_keys`` over all hits.

    hits: chunks of (pixel b * H * W + i * W + j (P,) long, key (P,) long, perspective-correct
    barycentrics (P, 3), float32 depth (P,)); shape (B, H, W); F faces per mesh. Returns
    ``face_index`` (B, H, W) long (-1 background), ``bary`` (B, H, W, 3) (0 background) and
    ``zbuf`` (B, H, W) (inf background) in ``dtype``, on ``device``.
    """
    B, H, W = shape
    npix = B * H * W
    best = torch.full((npix,), torch.iinfo(torch.long).max, dtype=torch.long, device=device)
    for pixel, key, _, _ in hits:
        best.scatter_reduce_(0, pixel, key, reduce="amin", include_self=True)
    face_index = torch.full((npix,), -1, dtype=torch.long, device=device)
    bary_map = torch.zeros(npix, 3, dtype=dtype, device=device)
    zbuf = torch.full((npix,), float("inf"), dtype=dtype, device=device)
    for pixel, key, bary, z32 in hits:
        win = torch.nonzero(best.index_select(0, pixel) == key).squeeze(1)
        pw = pixel.index_select(0, win)
        kw = key.index_select(0, win)
        face_index.index_copy_(0, pw, torch.remainder(kw & ((1 << _FACE_BITS) - 1), F))
        bary_map.index_copy_(0, pw, bary.index_select(0, win).to(dtype))
        zbuf.index_copy_(0, pw, z32.index_select(0, win).to(dtype))
    return face_index.view(B, H, W), bary_map.view(B, H, W, 3), zbuf.view(B, H, W)


def kernel_unavailable(device: torch.device) -> str | None:
    """None where ``hard_kernel`` runs on ``device``, else why not. The first call per device
    imports warp and compiles the kernel module (or loads it from warp's cache)."""
    key = "cpu" if device.type == "cpu" else f"cuda:{device.index if device.index is not None else 0}"
    if key not in _KERNEL_ERROR:
        try:
            from everybody.render import hard_kernel  # on use: warp is optional (module notes)

            hard_kernel.load(key)
            _KERNEL_ERROR[key] = None
        except Exception as e:  # noqa: BLE001 - no warp, no compiler for this device: the reference runs
            _KERNEL_ERROR[key] = f"the warp kernel cannot run on {key}: {type(e).__name__}: {e}"
    return _KERNEL_ERROR[key]


def _rasterize_kernel(
    etab: torch.Tensor,
    eown: torch.Tensor,
    kz: torch.Tensor,
    sel: P.FaceSelection,
    shape: tuple[int, int, int],
    F: int,
    dtype: torch.dtype,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    from everybody.render import hard_kernel  # on use: warp is optional (module notes)

    B, H, W = shape
    win, bary, zbuf = hard_kernel.zbuffer(etab, eown, kz, sel.x0, sel.y0, sel.nx, sel.ny, sel.batch, shape)
    hit = win != hard_kernel.NO_FACE
    face_index = torch.full(win.shape, -1, dtype=torch.long, device=win.device)
    face_index[hit] = torch.remainder(sel.keep.index_select(0, win[hit].long()), F)
    return face_index.view(B, H, W), bary.to(dtype).view(B, H, W, 3), zbuf.to(dtype).view(B, H, W)


def hard_part_labels(
    pix: torch.Tensor,
    depth: torch.Tensor,
    faces: torch.Tensor,
    face_parts: torch.Tensor,
    size: tuple[int, int],
    near: float = NEAR_PLANE,
    cull_backfaces: bool = False,
) -> torch.Tensor:
    """(B, H, W) uint8 label map: 0 background, ``face_parts + 1`` (1..6) for the visible face.

    face_parts: (F,) part ids 0..5 (``everybody.body.parts``). Same rules as ``rasterize``.
    """
    if face_parts.shape != (faces.shape[0],):
        raise ValueError(f"face_parts: expected ({faces.shape[0]},) part ids, got {tuple(face_parts.shape)}")
    face_index, _, _ = rasterize(pix, depth, faces, size, near=near, cull_backfaces=cull_backfaces)
    lut = torch.cat([torch.zeros(1, dtype=torch.long), face_parts.detach().to("cpu", torch.long) + 1])
    if int(lut.min()) < 0 or int(lut.max()) > 255:
        raise ValueError("face_parts: part ids must lie in 0..254")
    return (
        lut.to(face_index.device)
        .index_select(0, (face_index + 1).reshape(-1))
        .view(face_index.shape)
        .to(torch.uint8)
    )
