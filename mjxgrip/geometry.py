"""Geometry: finger parameters -> primitive boxes (pure jnp), finger and part meshes (trimesh).

Conventions: metres, radians; meshes are trimesh.Trimesh in metres with z up. The part frame has
its origin on the table-contact face (z = 0 is the face resting on the table), x along the part's
long axis.
"""

from __future__ import annotations

import numpy as np
import trimesh

# The built-in default part: a steel lever, a tapered stadium plate (two round bosses of different
# radii joined by their common tangents). Its outline is not rotationally symmetric, so theta is
# observable by vision, and its round ends are where a flat finger fails: squeezed between flat
# jaws a round end neither centres laterally nor turns back to theta = 0, while a V-groove does both.
LEVER_BOSS_CENTERS_M = (-0.014, 0.014)
LEVER_BOSS_RADII_M = (0.005, 0.004)
LEVER_THICKNESS_M = 0.008
LEVER_SEGMENTS = 20


def default_part_mesh() -> trimesh.Trimesh:
    """The built-in default part (42 mm x 10 mm x 8 mm steel lever), one convex hull.

    Returns:
      A watertight convex trimesh in metres, bottom face at z = 0, long axis along x, with at most
      64 vertices (MJX convex collision cost grows with the vertex count).
    """
    angles = np.linspace(0.0, 2.0 * np.pi, LEVER_SEGMENTS, endpoint=False)
    pts = []
    for cx, r in zip(LEVER_BOSS_CENTERS_M, LEVER_BOSS_RADII_M, strict=True):
        pts.append(np.stack([cx + r * np.cos(angles), r * np.sin(angles)], axis=-1))
    pts = np.concatenate(pts)
    top = np.concatenate([pts, np.full((len(pts), 1), LEVER_THICKNESS_M)], axis=-1)
    bottom = np.concatenate([pts, np.zeros((len(pts), 1))], axis=-1)
    hull = trimesh.convex.convex_hull(np.concatenate([bottom, top]))
    return hull
