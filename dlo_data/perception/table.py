"""Table plane from depth, for recordings whose camera.json has no camera-to-table transform.

The table fills most of an overhead view, so a robust plane fit (RANSAC on a sparse pixel grid,
then least squares on the inliers) of the measured points gives z = 0. The table frame's x axis
is the camera's x projected on the table, its origin the foot of the camera's optical axis.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from dlo_data.perception.camera import CameraModel
from dlo_data.perception.errors import PerceptionError


def fit_table_pose(depth: np.ndarray, camera: CameraModel, *, step: int = 8, seed: int = 0,
                   tolerance_m: float = 0.004, file: str | None = None,
                   frame: int | None = None) -> CameraModel:
    """The camera with T_table_from_camera fitted to the dominant plane of `depth`."""
    H, W = depth.shape
    vv, uu = np.mgrid[step // 2:H:step, step // 2:W:step]
    counts = depth[vv, uu].ravel().astype(np.float64)
    ok = counts > 0
    if ok.sum() < 30:
        raise PerceptionError("too little valid depth to find the table plane", file=file,
                              frame=frame)
    uv = np.column_stack([uu.ravel()[ok], vv.ravel()[ok]]).astype(np.float64)
    cam_id = replace(camera, T_table_from_camera=np.eye(4))
    pts = counts[ok, None] * camera.depth_scale * cam_id.rays(uv)  # camera frame
    rng = np.random.default_rng(seed)
    best, best_n = None, -1
    for _ in range(60):
        a, b, c = pts[rng.choice(len(pts), 3, replace=False)]
        n = np.cross(b - a, c - a)
        if np.linalg.norm(n) < 1e-12:
            continue
        n /= np.linalg.norm(n)
        inl = np.abs((pts - a) @ n) < tolerance_m
        if inl.sum() > best_n:
            best, best_n = inl, int(inl.sum())
    if best is None or best_n < 0.3 * len(pts):
        raise PerceptionError("no plane covers the view: cannot find the table (give "
                              "T_table_from_camera in camera.json)", file=file, frame=frame)
    q = pts[best]
    centre = q.mean(axis=0)
    n = np.linalg.svd(q - centre, full_matrices=False)[2][2]  # not the (N, N) U: 0.6 s
    if n @ -centre < 0:  # the table's normal points towards the camera
        n = -n
    # the optical axis meets the plane at the table frame's origin
    origin = np.array([0.0, 0.0, (centre @ n) / n[2]]) if abs(n[2]) > 1e-6 else centre
    x = np.array([1.0, 0.0, 0.0]) - n * n[0]
    x /= np.linalg.norm(x)
    y = np.cross(n, x)
    R_cam_from_table = np.column_stack([x, y, n])
    T_cam_from_table = np.eye(4)
    T_cam_from_table[:3, :3] = R_cam_from_table
    T_cam_from_table[:3, 3] = origin
    return camera.with_pose(np.linalg.inv(T_cam_from_table))
