"""Body measurements of a fitted mesh: height, chest, waist and hip circumferences, mass, BMI.

All lengths in metres, mass in kg, BMI in kg/m^2. Girths are measured on the **rest-pose** mesh
(``rest_vertices`` of FORMAT.md, the model's own frame: for Anny Z up, the body facing -Y; for
SMPL Y up, facing +Z), standing straight, like a tailor's tape:

* the body is cut by horizontal planes (``section_loops``: exact plane / mesh-edge
  intersections, one closed loop per connected piece of the cut);
* the **torso loop** of a cut is the loop whose convex hull contains the torso's axis at that
  height (the centroid of the torso-part vertices near the plane), so arm, hand and separate
  leg loops never count;
* a girth is the perimeter of the torso loop's **convex hull** (a tape bridges hollows such
  as the navel, the cleavage or the gap between the buttocks);
* landmarks, from the floor (lowest vertex) and the standing height H:

  - crotch: scanning down from 0.60 H, the first cut with no torso loop (the legs separate);
  - armpit: scanning up from 0.55 H, the first cut in which no separate arm loop (a loop made
    mostly of arm-part vertices) is left: the arms have joined the torso;
  - **chest** (bust): the widest torso girth between 6 % and 1.5 % of H below the armpits,
    the level of the nipples / the fullest part of the chest under the arms;
  - **hip**: the widest torso girth between 1 % and 10 % of H above the crotch (maximum
    protrusion of the buttocks; for a heavy body, possibly the belly);
  - **waist**: the model's own figure when its anthropometry gives one (Anny's waist
    circumference); otherwise the narrowest torso girth between the hip and chest bands.

Height, waist, mass and BMI come from the fit's ``anthropometry`` when present (Anny's own
measurements); without it, height is the rest mesh's extent along the up axis and mass is the
mesh volume times 985 kg/m^3 (the mesh must be closed).

Absolute scale: a body ``s`` times larger and ``s`` times farther away projects to the same
pixels, so one photo does not fix the scale; the fit takes the body model's size prior.
``scale_measurements`` applies a known height: lengths scale by ``s``, mass by ``s^3`` and BMI
(mass / height^2) by ``s``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "BODY_DENSITY",
    "Girths",
    "measure_girths",
    "measure_body",
    "rest_frame",
    "scale_factor",
    "scale_measurements",
    "section_loops",
    "hull_perimeter",
]

BODY_DENSITY = 985.0  # kg/m^3, as the SMPL adapter's anthropometry
TORSO, LEFT_ARM, RIGHT_ARM = 1, 2, 3
LENGTH_KEYS = ("height_m", "chest_m", "waist_m", "hip_m")


def _np(x: Any, dtype: Any = np.float64) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype)


def rest_frame(body_model: str) -> tuple[np.ndarray, np.ndarray]:
    """(up, forward) unit vectors of the rest-pose frame of a ``body_model`` id.

    Anny ("anny-..."): Z up, the body faces -Y. SMPL ("smpl..."): Y up, faces +Z.
    Raises ValueError for an unknown family.
    """
    family = body_model.partition("/")[0].lower()
    if family.startswith("anny"):
        return np.array([0.0, 0.0, 1.0]), np.array([0.0, -1.0, 0.0])
    if family.startswith("smpl"):
        return np.array([0.0, 1.0, 0.0]), np.array([0.0, 0.0, 1.0])
    raise ValueError(f"body_model {body_model!r}: unknown rest frame (expected anny-... or smpl...)")


def _plane_basis(up: np.ndarray) -> np.ndarray:
    """(3, 3) rows e1, e2, up: an orthonormal frame whose third axis is ``up``."""
    up = up / np.linalg.norm(up)
    helper = np.array([1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = helper - up * (helper @ up)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    return np.stack([e1, e2, up])


class _Slicer:
    """Horizontal cuts of one mesh (vertices already in a frame with height on axis 2)."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, vertex_parts: np.ndarray | None) -> None:
        self.v = vertices
        self.faces = faces
        e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
        e.sort(1)
        self.edges, inv = np.unique(e, axis=0, return_inverse=True)
        self.face_edges = inv.reshape(3, -1).T  # (F, 3) edge ids
        self.parts = vertex_parts
        self.torso = None if vertex_parts is None else vertices[vertex_parts == TORSO]
        if self.torso is not None and len(self.torso) < 3:
            self.torso = None

    def loops(self, z: float) -> list[tuple[np.ndarray, np.ndarray]]:
        """Loops of the cut at height z: list of (points (n, 2), edge vertex pairs (n, 2))."""
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import connected_components

        above = self.v[:, 2] >= z  # a vertex exactly on the plane counts as above: no degenerate cases
        ea, eb = self.edges[:, 0], self.edges[:, 1]
        cross = above[ea] != above[eb]
        if not cross.any():
            return []
        ids = np.nonzero(cross)[0]
        node = np.full(len(self.edges), -1, np.int64)
        node[ids] = np.arange(len(ids))
        fe = node[self.face_edges]  # (F, 3), -1 where the edge does not cross
        fe = fe[(fe >= 0).sum(1) == 2]
        fe = np.sort(fe, 1)[:, 1:]  # the two crossing edges of each cut face
        n = len(ids)
        graph = coo_matrix((np.ones(len(fe)), (fe[:, 0], fe[:, 1])), shape=(n, n))
        ncomp, comp = connected_components(graph, directed=False)
        a, b = self.v[ea[ids]], self.v[eb[ids]]
        t = (z - a[:, 2]) / (b[:, 2] - a[:, 2])
        pts = a[:, :2] + t[:, None] * (b[:, :2] - a[:, :2])
        pairs = self.edges[ids]
        return [(pts[comp == c], pairs[comp == c]) for c in range(ncomp)]

    def axis(self, z: float, band: float) -> np.ndarray:
        """(2,) the torso's axis at height z: centroid of the torso vertices within ``band``."""
        src = self.torso if self.torso is not None else self.v
        near = np.abs(src[:, 2] - z) < band
        if near.sum() < 8:
            near = np.argsort(np.abs(src[:, 2] - z))[:50]
        return src[near, :2].mean(0)

    def torso_loop(self, z: float, band: float) -> tuple[np.ndarray | None, list]:
        """(points of the torso loop or None, all loops) of the cut at height z."""
        loops = self.loops(z)
        c = self.axis(z, band)
        best = None
        for pts, _ in loops:
            if len(pts) >= 3 and _hull_contains(pts, c):
                if best is None or len(pts) > len(best):
                    best = pts
        return best, loops

    def arm_loops(self, loops: list, torso: np.ndarray | None) -> int:
        """Number of loops (other than the torso's) made mostly of arm-part vertices."""
        if self.parts is None:
            return 0
        n = 0
        for pts, pairs in loops:
            if torso is not None and pts is torso:
                continue
            arm = np.isin(self.parts[pairs], (LEFT_ARM, RIGHT_ARM)).all(1)
            n += int(arm.mean() > 0.5)
        return n


def _hull_contains(pts: np.ndarray, c: np.ndarray) -> bool:
    from scipy.spatial import ConvexHull, QhullError

    try:
        hull = ConvexHull(pts)
    except (QhullError, ValueError):
        return False
    return bool((hull.equations[:, :2] @ c + hull.equations[:, 2] <= 1e-9).all())


def hull_perimeter(points: np.ndarray) -> float:
    """Perimeter (same unit as the points) of the convex hull of (n, 2) points; 0 when degenerate."""
    from scipy.spatial import ConvexHull, QhullError

    pts = np.asarray(points, np.float64)
    if len(pts) < 3:
        return 0.0
    try:
        return float(ConvexHull(pts).area)  # in 2-D, qhull's "area" is the perimeter
    except (QhullError, ValueError):
        return 0.0


def section_loops(vertices: Any, faces: Any, height: float, up: Any = (0.0, 0.0, 1.0)) -> list[np.ndarray]:
    """Loops of the cut of a mesh by the plane ``vertices @ up == height``: a list of (n, 3) points
    (unordered) in the mesh's frame, one per connected piece of the cut."""
    basis = _plane_basis(np.asarray(up, np.float64))
    v = _np(vertices) @ basis.T
    s = _Slicer(v, _np(faces, np.int64), None)
    return [np.concatenate([p, np.full((len(p), 1), height)], 1) @ basis for p, _ in s.loops(height)]


@dataclass
class Girths:
    """Torso girths (m) of a rest-pose mesh and the heights (m above the floor) they were taken at.

    ``waist_m`` here is the narrowest torso girth (natural waist). Landmarks that could not be
    found fall back to fixed fractions of the height (crotch 0.47 H, armpit 0.75 H) and are
    listed in ``notes``.
    """

    height_m: float
    chest_m: float
    waist_m: float
    hip_m: float
    chest_level_m: float
    waist_level_m: float
    hip_level_m: float
    crotch_m: float
    armpit_m: float
    notes: tuple[str, ...] = ()


def measure_girths(
    rest_vertices: Any, faces: Any, vertex_parts: Any, *, up: Any = (0.0, 0.0, 1.0), step: float = 0.005
) -> Girths:
    """Chest, natural-waist and hip girths of one rest-pose mesh (N, 3), metres (module docstring).

    faces (F, 3); vertex_parts (N,) part ids 0..5 (1 = torso, 2/3 = arms); ``up`` the frame's up
    axis (see ``rest_frame``); ``step`` the scan step as a fraction of the height.
    """
    basis = _plane_basis(np.asarray(up, np.float64))
    v = _np(rest_vertices) @ basis.T
    parts = _np(vertex_parts, np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or parts.shape != (len(v),):
        raise ValueError(f"rest_vertices (N, 3) and vertex_parts (N,) expected, got {v.shape}, {parts.shape}")
    floor = float(v[:, 2].min())
    H = float(v[:, 2].max()) - floor
    if not H > 0:
        raise ValueError("rest_vertices: the mesh has no height")
    s = _Slicer(v, _np(faces, np.int64), parts)
    band = 0.03 * H
    notes: list[str] = []

    def level(frac: float) -> float:
        return floor + frac * H

    crotch = None
    for frac in np.arange(0.60, 0.30, -step):
        torso, _ = s.torso_loop(level(frac), band)
        if torso is None:
            crotch = frac + step / 2
            break
    if crotch is None:
        crotch = 0.47
        notes.append("crotch not found: assumed at 0.47 x height")
    armpit = None
    for frac in np.arange(0.55, 0.92, step):
        torso, loops = s.torso_loop(level(frac), band)
        if torso is not None and s.arm_loops(loops, torso) == 0:
            armpit = frac - step / 2
            break
    if armpit is None:
        armpit = 0.75
        notes.append("armpits not found: assumed at 0.75 x height")

    def girths(lo: float, hi: float) -> tuple[np.ndarray, np.ndarray]:
        fr = np.arange(lo, hi + 1e-9, step)
        per = []
        for f in fr:
            torso, _ = s.torso_loop(level(f), band)
            per.append(hull_perimeter(torso) if torso is not None else 0.0)
        return fr, np.asarray(per)

    fr_c, g_c = girths(armpit - 0.06, armpit - 0.015)
    fr_h, g_h = girths(crotch + 0.01, crotch + 0.10)
    ic, ih = int(g_c.argmax()), int(g_h.argmax())
    fr_w, g_w = girths(fr_h[ih] + 0.02, fr_c[ic] - 0.02) if fr_c[ic] - fr_h[ih] > 0.05 else (fr_h, g_h)
    g_w = np.where(g_w > 0, g_w, np.inf)
    iw = int(g_w.argmin())
    if not math.isfinite(g_w[iw]) or g_c[ic] <= 0 or g_h[ih] <= 0:
        notes.append("no torso section found at some landmark (is the mesh closed, with torso part ids?)")
    return Girths(
        height_m=H,
        chest_m=float(g_c[ic]),
        waist_m=float(g_w[iw]) if math.isfinite(g_w[iw]) else 0.0,
        hip_m=float(g_h[ih]),
        chest_level_m=float(fr_c[ic] * H),
        waist_level_m=float(fr_w[iw] * H),
        hip_level_m=float(fr_h[ih] * H),
        crotch_m=float(crotch * H),
        armpit_m=float(armpit * H),
        notes=tuple(notes),
    )


def _volume(v: np.ndarray, faces: np.ndarray) -> float:
    """Enclosed volume (m^3) of a closed, consistently wound mesh (absolute value)."""
    tri = v[faces]
    return abs(float(np.einsum("fi,fi->f", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum()) / 6.0)


def measure_body(
    rest_vertices: Any,
    faces: Any,
    vertex_parts: Any,
    anthropometry: Mapping[str, Any] | None = None,
    *,
    body_model: str = "anny",
) -> dict[str, Any]:
    """Measurements of one fitted body at the fit's own scale (no ``--height`` applied).

    Returns ``height_m``, ``chest_m``, ``waist_m``, ``hip_m`` (m), ``mass_kg``, ``bmi`` (mass /
    height^2) and ``girths`` (the :class:`Girths` record). Height, waist and mass are taken from
    ``anthropometry`` when it has finite values, else computed from the mesh.
    """
    up, _ = rest_frame(body_model)
    g = measure_girths(rest_vertices, faces, vertex_parts, up=up)
    a = {k: float(v) for k, v in (anthropometry or {}).items() if _finite(v)}
    height = a.get("height_m", g.height_m)
    mass = a.get("mass_kg")
    if mass is None:
        mass = _volume(_np(rest_vertices), _np(faces, np.int64)) * BODY_DENSITY
    return {
        "height_m": height,
        "chest_m": g.chest_m,
        "waist_m": a.get("waist_m", g.waist_m),
        "hip_m": g.hip_m,
        "mass_kg": mass,
        "bmi": mass / height**2,
        "girths": g,
    }


def _finite(v: Any) -> bool:
    try:
        return math.isfinite(float(v))
    except (TypeError, ValueError):
        return False


def scale_factor(fitted_height_m: float, height_m: float | None) -> float:
    """s = height_m / fitted height (1 without a known height). Raises ValueError for a bad height."""
    if height_m is None:
        return 1.0
    if not (_finite(height_m) and 0.3 <= float(height_m) <= 3.0):
        raise ValueError(f"height: expected a standing height in metres (0.3..3), got {height_m!r}")
    if not (_finite(fitted_height_m) and fitted_height_m > 0):
        raise ValueError(f"fitted height must be positive, got {fitted_height_m!r}")
    return float(height_m) / float(fitted_height_m)


def scale_measurements(m: Mapping[str, Any], s: float) -> dict[str, Any]:
    """Measurements of the body scaled by ``s``: lengths x s, mass x s^3, BMI x s (= mass / h^2)."""
    out = dict(m)
    for k in LENGTH_KEYS:
        if k in out and out[k] is not None:
            out[k] = float(out[k]) * s
    if out.get("mass_kg") is not None:
        out["mass_kg"] = float(out["mass_kg"]) * s**3
    if out.get("bmi") is not None:
        out["bmi"] = float(out["bmi"]) * s
    return out
