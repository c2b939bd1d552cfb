"""An independent depth oracle: Open3D's ray caster on the same mesh, pose and scale."""

import numpy as np
import open3d as o3d

from render.camera import pixel_rays


def posed_vertices(vertices: np.ndarray, T_cam_obj: np.ndarray, scale: np.ndarray) -> np.ndarray:
    return (np.asarray(vertices) * scale) @ T_cam_obj[:3, :3].T + T_cam_obj[:3, 3]


def raycast(vertices: np.ndarray, faces: np.ndarray, K: np.ndarray, height: int, width: int):
    """Depth (H, W) metres (0 = miss), triangle ids (H, W) and barycentrics (H, W, 2)."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.asarray(vertices, dtype=np.float32)),
        o3d.core.Tensor(np.asarray(faces, dtype=np.uint32)),
    )
    rays = pixel_rays(K, height, width)
    dirs = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
    query = np.concatenate([np.zeros_like(dirs), dirs], -1).reshape(-1, 6).astype(np.float32)
    hit = scene.cast_rays(o3d.core.Tensor(query))
    t = hit["t_hit"].numpy().reshape(height, width)
    depth = np.where(np.isfinite(t), t * dirs[..., 2], 0.0)
    ids = hit["primitive_ids"].numpy().reshape(height, width).astype(np.int64)
    uv = hit["primitive_uvs"].numpy().reshape(height, width, 2)
    return depth, ids, uv
