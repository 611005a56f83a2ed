"""Pictures people would rather look at than read: overlays, side views, mesh files, plots."""

from everybody.viz.mesh_io import export_mesh
from everybody.viz.overlays import (
    PART_COLORS,
    draw_keypoints,
    overlay_labels,
    render_mesh_view,
    save_fit_pictures,
)

__all__ = ["export_mesh", "PART_COLORS", "draw_keypoints", "overlay_labels", "render_mesh_view", "save_fit_pictures"]
