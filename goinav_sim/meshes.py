"""Textured box meshes shared by the scene and the curtain (SAPIEN axes, UVs in world metres).

:func:`box_mesh` gives an axis-aligned box's vertices, triangles, normals and UVs; the UVs are laid
out in world metres over the texture's tile, so adjacent boxes (the curtain's slats, barriers of
any width) continue one texture pattern. :func:`textured_box_shape` wraps it as a SAPIEN render shape.
Its own module so that ``goinav_sim.curtain`` and ``goinav_sim.scene`` both use it without importing
each other (textures: ``goinav_sim.textures``; materials: ``goinav_sim.scene``).
"""

from __future__ import annotations

import numpy as np

from goinav_sim.textures import TEXTURE_TILE_M


def box_mesh(
    half_size, uv_origin=(0.0, 0.0, 0.0), tile: float | tuple[float, float] = TEXTURE_TILE_M
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Vertices, triangles, normals and UVs of an axis-aligned box in SAPIEN axes, centred at 0.

    UVs are world metres over ``tile`` (the metres one texture covers, one value or (u, v)) measured
    from ``-uv_origin`` (the box's position in the texture's world frame), so adjacent boxes (curtain
    slats) continue the pattern. Side faces use (horizontal, vertical) as (u, v); top and bottom (x, y).
    """
    tile_uv = np.broadcast_to(np.asarray(tile, dtype=np.float64), (2,))
    hx, hy, hz = (float(h) for h in half_size)
    ox, oy, oz = (float(o) for o in uv_origin)
    # (normal axis, sign, a-axis, b-axis) with a x b = sign * normal, so (0,1,2),(0,2,3) is CCW outside.
    faces = [(0, 1, 1, 2), (0, -1, 2, 1), (1, 1, 2, 0), (1, -1, 0, 2), (2, 1, 0, 1), (2, -1, 1, 0)]
    half = np.array([hx, hy, hz])
    origin = np.array([ox, oy, oz])
    verts, norms, uvs, tris = [], [], [], []
    for n, (axis, sign, a, b) in enumerate(faces):
        corners = []
        for sa, sb in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
            p = np.zeros(3)
            p[axis] = sign * half[axis]
            p[a] = sa * half[a]
            p[b] = sb * half[b]
            corners.append(p)
        corners = np.array(corners)
        normal = np.zeros(3)
        normal[axis] = sign
        world = corners + origin
        if axis == 2:  # top/bottom: (x, y)
            uv = world[:, [0, 1]]
        else:  # sides: horizontal axis then z (up)
            horizontal = 1 if axis == 0 else 0
            uv = np.stack([world[:, horizontal], world[:, 2]], axis=1)
        verts.append(corners)
        norms.append(np.repeat(normal[None], 4, axis=0))
        uvs.append(uv / tile_uv)
        tris.append(np.array([[0, 1, 2], [0, 2, 3]]) + 4 * n)
    return (
        np.concatenate(verts).astype(np.float32),
        np.concatenate(tris).astype(np.uint32),
        np.concatenate(norms).astype(np.float32),
        np.concatenate(uvs).astype(np.float32),
    )


def textured_box_shape(half_size, material, uv_origin=(0.0, 0.0, 0.0), tile=TEXTURE_TILE_M):
    """A RenderShapeTriangleMesh box (SAPIEN axes) whose texture is laid out in world metres."""
    import sapien

    v, t, n, uv = box_mesh(half_size, uv_origin, tile)
    return sapien.render.RenderShapeTriangleMesh(v, t, n, uv, material)
