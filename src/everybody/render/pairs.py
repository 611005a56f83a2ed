"""Face-pixel pair enumeration shared by the hard and the soft rasteriser.

Conventions
-----------
* Pixel ``(i, j)`` (row ``i``, column ``j``) has its centre at ``x = j + 0.5, y = i + 0.5``;
  the origin is the top-left corner of the top-left pixel, ``y`` points down.
* A face is paired with the pixels whose centres lie in its axis-aligned bounding box grown
  by ``margin`` pixels (0 for the hard rasteriser, the blur radius for the soft one), clamped
  to the image: ``enumerate_pairs`` lists them all; ``box_rows`` / ``group_spans`` cut them
  into row spans (which the soft rasteriser narrows further) grouped by width. Nothing dense
  in faces x pixels is ever built: pairs come from per-face box sizes with
  ``repeat_interleave`` / ``arange`` arithmetic.
* Faces are addressed by a flat index ``b * F + f`` into the batch of faces and pixels by
  ``b * H * W + i * W + j``.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import torch

# Pixel coordinates are clamped to +-COORD_LIMIT before any rasterisation: vertices far
# outside the image (for instance just in front of the near plane) stay finite and exact
# enough inside the image.
COORD_LIMIT = 1.0e5


def check_mesh_inputs(
    pix: torch.Tensor, depth: torch.Tensor, faces: torch.Tensor, size: tuple[int, int]
) -> tuple[int, int]:
    """Validate the renderer inputs; returns (H, W). Raises ValueError naming the field."""
    if pix.ndim != 3 or pix.shape[-1] != 2:
        raise ValueError(f"pix: expected (B, N, 2) pixel positions, got {tuple(pix.shape)}")
    if depth.shape != pix.shape[:2]:
        raise ValueError(f"depth: expected {tuple(pix.shape[:2])} to match pix, got {tuple(depth.shape)}")
    if not pix.is_floating_point() or not depth.is_floating_point():
        raise ValueError(f"pix/depth: expected floating-point tensors, got {pix.dtype} and {depth.dtype}")
    if faces.ndim != 2 or faces.shape[1] != 3 or faces.dtype not in (torch.int32, torch.int64):
        raise ValueError(
            f"faces: expected (F, 3) integer vertex indices, got {tuple(faces.shape)} {faces.dtype}"
        )
    if faces.numel() and (int(faces.min()) < 0 or int(faces.max()) >= pix.shape[1]):
        raise ValueError(f"faces: vertex indices must lie in [0, {pix.shape[1]})")
    if len(size) != 2 or int(size[0]) <= 0 or int(size[1]) <= 0:
        raise ValueError(f"size: expected (H, W) with positive entries, got {size!r}")
    return int(size[0]), int(size[1])


@dataclass
class FaceSelection:
    """The faces of a batch that get rasterised, with their pixel boxes (all (K,) long).

    keep: flat index b * F + f; batch: b; vidx (K, 3): flat vertex index b * N + faces[f];
    x0, y0, nx, ny: the pixel box (see ``pixel_boxes``, never empty); area: (K,) twice the
    signed screen area (float, detached; < 0 for faces winding counter-clockwise on screen).
    """

    keep: torch.Tensor
    batch: torch.Tensor
    vidx: torch.Tensor
    x0: torch.Tensor
    y0: torch.Tensor
    nx: torch.Tensor
    ny: torch.Tensor
    area: torch.Tensor


def edge_neighbours(faces: torch.Tensor) -> torch.Tensor:
    """(F, 3) long: the face across edge k (vertices k -> k + 1) of every face, -1 if none.

    A neighbour is a face holding the reversed edge (k + 1 -> k), as in a consistently
    oriented mesh (one of them if there are several); an edge without a reversed twin (a
    boundary, or faces wound inconsistently) gets -1.
    """
    f = faces.to(torch.long)
    if f.numel() == 0:
        return torch.full_like(f, -1)
    a, b = f, f.roll(-1, 1)  # edge k: a[:, k] -> b[:, k]
    n = int(f.max()) + 1
    key = (a * n + b).reshape(-1)
    twin = (b * n + a).reshape(-1)
    order = torch.argsort(key)
    sk = key[order]
    pos = torch.searchsorted(sk, twin).clamp_max(sk.numel() - 1)
    nb = torch.where(sk[pos] == twin, torch.div(order[pos], 3, rounding_mode="floor"), -1)
    return nb.view(-1, 3)


_NEIGHBOURS: dict[int, tuple[weakref.ref, int, torch.Tensor]] = {}


def edge_neighbours_cached(faces: torch.Tensor) -> torch.Tensor:
    """``edge_neighbours(faces)``, computed once per faces tensor (a body model's topology is
    rendered at every iteration of a fit; the argsort and search cost as much as the rest of
    a small render). Keyed on the tensor object and its version counter, so an in-place
    change of ``faces`` recomputes; the entry goes when the tensor does."""
    key = id(faces)
    hit = _NEIGHBOURS.get(key)
    if hit is not None and hit[0]() is faces and hit[1] == faces._version:
        return hit[2]
    nb = edge_neighbours(faces)
    _NEIGHBOURS[key] = (weakref.ref(faces, lambda _, k=key: _NEIGHBOURS.pop(k, None)), faces._version, nb)
    return nb


def twice_area(xy: torch.Tensor) -> torch.Tensor:
    """(...,) cross(p1 - p0, p2 - p0) of (..., 3, 2) triangles."""
    return (xy[..., 1, 0] - xy[..., 0, 0]) * (xy[..., 2, 1] - xy[..., 0, 1]) - (
        xy[..., 1, 1] - xy[..., 0, 1]
    ) * (xy[..., 2, 0] - xy[..., 0, 0])


@torch.no_grad()
def select_faces(
    pix: torch.Tensor,
    depth: torch.Tensor,
    faces: torch.Tensor,
    size: tuple[int, int],
    near: float,
    margin: float,
    cull_backfaces: bool,
    min_area: float = 0.0,
) -> FaceSelection:
    """Faces to rasterise: every vertex at depth > near and finite, |twice area| > min_area,
    counter-clockwise on screen if ``cull_backfaces``, and a pixel box (grown by ``margin``)
    that meets the image. Coordinates are clamped to +-COORD_LIMIT first."""
    B, N = depth.shape
    F = faces.shape[0]
    fl = faces.to(device=pix.device, dtype=torch.long).reshape(-1)
    xy = pix.detach().index_select(1, fl).view(B, F, 3, 2)
    z = depth.detach().index_select(1, fl).view(B, F, 3)
    valid = (z > near).all(-1) & torch.isfinite(z).all(-1) & torch.isfinite(xy).flatten(-2).all(-1)
    xy = xy.clamp(-COORD_LIMIT, COORD_LIMIT)
    area = twice_area(xy)
    valid &= area.abs() > min_area
    if cull_backfaces:
        valid &= area < 0
    x0, y0, nx, ny = pixel_boxes(xy.amin(-2), xy.amax(-2), size, margin)
    valid &= (nx > 0) & (ny > 0)
    keep = torch.nonzero(valid.reshape(-1)).squeeze(1)
    batch = torch.div(keep, F, rounding_mode="floor")
    vidx = fl.view(F, 3).index_select(0, keep - batch * F) + (batch * N)[:, None]
    sel = [t.reshape(-1).index_select(0, keep) for t in (x0, y0, nx, ny, area)]
    return FaceSelection(keep, batch, vidx, *sel)


def gather_faces(
    pix: torch.Tensor, depth: torch.Tensor, vidx: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Vertex positions (K, 3, 2), clamped to +-COORD_LIMIT, and depths (K, 3) of selected
    faces (differentiable)."""
    flat = vidx.reshape(-1)
    xy = pix.reshape(-1, 2).index_select(0, flat).view(-1, 3, 2).clamp(-COORD_LIMIT, COORD_LIMIT)
    return xy, depth.reshape(-1).index_select(0, flat).view(-1, 3)


def pixel_boxes(
    lo: torch.Tensor, hi: torch.Tensor, size: tuple[int, int], margin: float
) -> tuple[torch.Tensor, ...]:
    """Pixel ranges whose centres lie in the box [lo - margin, hi + margin], clamped to the image.

    lo, hi: (..., 2) box corners (x, y) in pixels. Returns x0, y0, nx, ny, each (...) long:
    first column / row and the number of columns / rows (0 when the box misses the image).
    """
    H, W = size
    lim = torch.tensor([W, H], dtype=lo.dtype, device=lo.device) + margin + 2.0
    lo = torch.minimum(torch.maximum(lo - margin - 0.5, -2.0 - lim), lim)
    hi = torch.minimum(torch.maximum(hi + margin - 0.5, -2.0 - lim), lim)
    first = torch.ceil(lo).long()
    last = torch.floor(hi).long()
    first = torch.maximum(first, torch.zeros_like(first))
    last = torch.minimum(last, torch.tensor([W - 1, H - 1], device=lo.device))
    n = (last - first + 1).clamp_min(0)
    return first[..., 0], first[..., 1], n[..., 0], n[..., 1]


def chunk_ranges(costs: torch.Tensor, budget: int) -> list[tuple[int, int]]:
    """Split a sequence with non-negative integer costs into contiguous [start, end) ranges
    of total cost <= budget (an item costlier than the budget gets a range of its own)."""
    n = int(costs.numel())
    if n == 0:
        return []
    cs = torch.cumsum(costs.detach().to("cpu", torch.long), 0)
    out: list[tuple[int, int]] = []
    start = 0
    while start < n:
        before = int(cs[start - 1]) if start > 0 else 0
        end = int(torch.searchsorted(cs, torch.tensor(before + budget), right=True))
        end = max(end, start + 1)
        out.append((start, end))
        start = end
    return out


def enumerate_pairs(
    x0: torch.Tensor, y0: torch.Tensor, nx: torch.Tensor, ny: torch.Tensor
) -> tuple[torch.Tensor, ...]:
    """All (face, row, column) pairs of the boxes given per face, grouped by face.

    x0, y0, nx, ny: (K,) long boxes (see ``pixel_boxes``). Returns (face, row, col), each
    (P,) long with P = sum(nx * ny); ``face`` indexes the K boxes, in increasing order.
    """
    counts = nx * ny
    k = torch.arange(counts.numel(), device=counts.device)
    face = torch.repeat_interleave(k, counts)
    start = torch.cumsum(counts, 0) - counts
    local = torch.arange(face.numel(), device=counts.device) - start.index_select(0, face)
    w = nx.index_select(0, face)
    row = y0.index_select(0, face) + torch.div(local, w, rounding_mode="floor")
    col = x0.index_select(0, face) + torch.remainder(local, w)
    return face, row, col


@dataclass
class SpanPlan:
    """Row spans of face boxes, grouped by width and cut into chunks.

    face: (S,) long index of each span's face (into the K boxes); row: (S,) long, the span's
    pixel row; col: (S,) long, its first column relative to the face box's ``x0``;
    chunks: (first span, end span, width): all spans of a chunk are exactly ``width``
    columns wide, so a chunk is a dense (width x spans) block of pairs.
    """

    face: torch.Tensor
    row: torch.Tensor
    col: torch.Tensor
    chunks: list[tuple[int, int, int]]

    @property
    def num_pairs(self) -> int:
        return sum((e - s) * w for s, e, w in self.chunks)


def box_rows(y0: torch.Tensor, ny: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(face, row) of every row of every box, (R,) long each, grouped by face."""
    face = torch.repeat_interleave(torch.arange(ny.numel(), device=ny.device), ny)
    pos = torch.repeat_interleave(torch.cumsum(ny, 0) - ny, ny)
    row = y0.index_select(0, face) + torch.arange(face.numel(), device=ny.device) - pos
    return face, row


def group_spans(
    face: torch.Tensor, row: torch.Tensor, col: torch.Tensor, width: torch.Tensor, budget: int
) -> SpanPlan:
    """Drop empty spans, sort the rest by width and chunk them: a chunk holds spans of one
    width and at most ``budget`` pairs (one span at least)."""
    wmax = int(width.max()) if width.numel() else 0
    small = torch.uint8 if wmax < 256 else torch.int32  # small keys sort fast (radix)
    order = torch.argsort(width.to(small), stable=True)
    counts = torch.bincount(width, minlength=wmax + 1)
    order = order[int(counts[0]) :]  # empty spans sort first: drop them
    face, row, col = (t.index_select(0, order) for t in (face, row, col))
    chunks: list[tuple[int, int, int]] = []
    s = 0
    for w, n in enumerate(counts.tolist()):
        if w == 0 or n == 0:
            continue
        per = max(1, budget // w)
        for c in range(0, n, per):
            chunks.append((s + c, s + min(n, c + per), w))
        s += n
    return SpanPlan(face=face, row=row, col=col, chunks=chunks)


def build_spans(y0: torch.Tensor, nx: torch.Tensor, ny: torch.Tensor, budget: int) -> SpanPlan:
    """Full-width row spans of the boxes (one per face and box row), chunked by width."""
    face, row = box_rows(y0, ny)
    return group_spans(face, row, torch.zeros_like(row), nx.index_select(0, face), budget)
