"""Rigid transforms and projection, in pycolmap's conventions.

Transforms are named by what they map: `cam_from_world` takes world points into the camera
frame (x_cam = R @ x_world + t). Pixel coordinates follow COLMAP: the centre of the top-left
pixel is (0.5, 0.5).
"""
from __future__ import annotations

import numpy as np
import pycolmap

from .errors import FuseLocError


def project_to_so3(R: np.ndarray) -> np.ndarray:
    """Nearest rotation matrix (SVD), so matrices orthonormal only to ~1e-6 behave exactly."""
    U, _, Vt = np.linalg.svd(np.asarray(R, dtype=np.float64))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle of a rotation matrix in degrees, via atan2 (accurate for tiny angles, unlike acos)."""
    R = project_to_so3(R)
    axis_sin = np.linalg.norm([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2
    cos = (np.trace(R) - 1) / 2
    return float(np.degrees(np.arctan2(axis_sin, cos)))


def rigid(R: np.ndarray, t: np.ndarray) -> pycolmap.Rigid3d:
    """A pycolmap.Rigid3d from a rotation matrix (projected to SO(3)) and translation."""
    return pycolmap.Rigid3d(pycolmap.Rotation3d(project_to_so3(R)), np.asarray(t, dtype=np.float64))


def quat_wxyz(rotation: pycolmap.Rotation3d) -> np.ndarray:
    """The rotation's unit quaternion `[4]` float64 in the (qw, qx, qy, qz) order of COLMAP's
    text files (and NVM, Cambridge, the service's JSON); pycolmap itself stores x, y, z, w."""
    qx, qy, qz, qw = rotation.quat
    return np.array([qw, qx, qy, qz], dtype=np.float64)


def rotation_from_wxyz(q_wxyz) -> pycolmap.Rotation3d:
    """pycolmap.Rotation3d from a (qw, qx, qy, qz) quaternion `[4]`, normalised to unit length
    (pycolmap does not normalise; callers that care check the norm first)."""
    qw, qx, qy, qz = np.asarray(q_wxyz, dtype=np.float64)
    q = np.array([qx, qy, qz, qw])
    return pycolmap.Rotation3d(q / np.linalg.norm(q))


def camera_center(cam_from_world: pycolmap.Rigid3d) -> np.ndarray:
    """Camera centre in world coordinates, `[3]`."""
    R = cam_from_world.rotation.matrix()
    return -R.T @ cam_from_world.translation


def to_camera(cam_from_world: pycolmap.Rigid3d, points_world: np.ndarray) -> np.ndarray:
    """`[N x 3]` world points into the camera frame."""
    R = cam_from_world.rotation.matrix()
    return np.asarray(points_world, dtype=np.float64) @ R.T + cam_from_world.translation


def project(camera: pycolmap.Camera, cam_from_world: pycolmap.Rigid3d, points_world: np.ndarray):
    """Project `[N x 3]` world points. Returns (pixels `[N x 2]`, depth `[N]`); pixels of points
    behind the camera are NaN."""
    pc = to_camera(cam_from_world, points_world)
    depth = pc[:, 2]
    pix = np.full((len(pc), 2), np.nan)
    front = depth > 1e-9
    if front.any():
        pix[front] = camera.img_from_cam(pc[front])
    return pix, depth


def _as_rigid(pose) -> pycolmap.Rigid3d:
    """Accept a pycolmap.Rigid3d or a cam_from_world matrix `[3 x 4]` / `[4 x 4]`."""
    if isinstance(pose, pycolmap.Rigid3d):
        return pose
    m = np.asarray(pose, dtype=np.float64)
    if m.shape not in ((3, 4), (4, 4)):
        raise FuseLocError(f"pose must be a pycolmap.Rigid3d or a [3 x 4] matrix, got {type(pose).__name__} {m.shape}")
    return rigid(m[:3, :3], m[:3, 3])


def pose_error(cam_from_world_est, cam_from_world_gt) -> tuple[float, float]:
    """(translation_error_m, rotation_error_deg) of one estimate.

    translation: |c_est - c_gt|, the distance of the camera centres (not of the translation
    vectors, which depend on the rotation). rotation: the angle of R_est R_gt^T, projected to
    SO(3) and measured with atan2, so it stays exact for tiny angles and for rotations that are
    orthonormal only to ~1e-6. Poses are pycolmap.Rigid3d (or `[3 x 4]` cam_from_world matrices).
    """
    est, gt = _as_rigid(cam_from_world_est), _as_rigid(cam_from_world_gt)
    dt = float(np.linalg.norm(camera_center(est) - camera_center(gt)))
    dR = est.rotation.matrix() @ gt.rotation.matrix().T
    return dt, rotation_angle_deg(dR)
