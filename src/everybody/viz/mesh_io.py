"""Mesh export in standard formats (PLY, OBJ, GLB via trimesh), coloured by body part."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from everybody.viz.overlays import PART_COLORS


def export_mesh(path: str | Path, vertices, faces, face_parts=None) -> Path:
    """Write a mesh (metres) to ``path``; the format follows the suffix (.ply, .obj, .glb).

    With ``face_parts`` (F,) the faces are coloured with ``PART_COLORS``. Written atomically.
    """
    import trimesh  # 0.5 s to import: only when a mesh is written

    path = Path(path)
    v = np.asarray(vertices.detach().cpu() if hasattr(vertices, "detach") else vertices, np.float64)
    f = np.asarray(faces.detach().cpu() if hasattr(faces, "detach") else faces, np.int64)
    mesh = trimesh.Trimesh(v, f, process=False)
    if face_parts is not None:
        fp = np.asarray(face_parts.detach().cpu() if hasattr(face_parts, "detach") else face_parts, np.int64)
        colors = np.concatenate([PART_COLORS[fp + 1], np.full((len(fp), 1), 255, np.uint8)], 1)
        mesh.visual.face_colors = colors
    suffix = path.suffix.lower().lstrip(".")
    if suffix not in ("ply", "obj", "glb"):
        raise ValueError(f"{path}: unsupported mesh format {suffix!r}; use .ply, .obj or .glb")
    data = mesh.export(file_type=suffix)
    if isinstance(data, str):
        data = data.encode()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)
    return path
