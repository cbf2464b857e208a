"""The one ray caster: open3d's RaycastingScene over a triangle mesh, through a camera of our
convention (:mod:`tasks.core.geometry`).  Used to render depth, face ids and visibility by
the texture, held-out evaluation, mesh pictures and ground-truth evaluation.
"""

from __future__ import annotations

import numpy as np

from tasks.core.geometry import k_to_colmap


class RayCaster:
    """open3d ray casting of one mesh at full image resolution (z-buffer and face ids)."""

    def __init__(self, V: np.ndarray, F: np.ndarray):
        from tasks.core.o3d import import_open3d

        self.o3d = import_open3d()
        self.scene = self.o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(
            self.o3d.core.Tensor(np.ascontiguousarray(V, np.float32)),
            self.o3d.core.Tensor(np.ascontiguousarray(F, np.uint32)),
        )

    def cast(self, K: np.ndarray, pose: np.ndarray, width: int, height: int):
        """(H, W) z-depth (inf: no hit), (H, W) uint32 face id, (H, W, 2) barycentrics.

        Rays go through our pixel centres (:mod:`tasks.core.geometry`); barycentrics (b1, b2) put
        the hit at ``v0 + b1 (v1 - v0) + b2 (v2 - v0)``.
        """
        ans = self.scene.cast_rays(pinhole_rays(self.o3d, K, pose, width, height))
        return (
            ans["t_hit"].numpy().reshape(height, width),
            ans["primitive_ids"].numpy().reshape(height, width),
            ans["primitive_uvs"].numpy().reshape(height, width, 2),
        )


def pinhole_rays(o3d, K: np.ndarray, cam_from_world: np.ndarray, width: int, height: int):
    """open3d rays (a (height, width, 6) tensor: origin, world-frame direction) through our
    pixel centres of a (width, height) camera ``K`` (:mod:`tasks.core.geometry`) at pose
    ``cam_from_world`` (3, 4); ``o3d``: the open3d module."""
    ext = np.vstack([np.asarray(cam_from_world, np.float64), [0.0, 0.0, 0.0, 1.0]])
    return o3d.t.geometry.RaycastingScene.create_rays_pinhole(
        intrinsic_matrix=o3d.core.Tensor(k_to_colmap(K)),
        extrinsic_matrix=o3d.core.Tensor(ext),
        width_px=int(width),
        height_px=int(height),
    )
