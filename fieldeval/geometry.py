"""Pinhole camera over a flat ground plane (Nasir et al. 2023, Eq 1-5).

Frames are those of docs/conventions.md: vehicle/field x lateral (right), y forward,
z up; camera in the ROS optical convention (x right, y down, z forward).
All lengths in metres, angles in radians, pixels as floats (pixel centres at integers).
"""

from __future__ import annotations

import numpy as np


def intrinsic_matrix(fx_px: float, fy_px: float, cx_px: float, cy_px: float) -> np.ndarray:
    """Intrinsic part of the camera matrix M (Nasir Eq 2): f/rho in pixels, principal point."""
    return np.array([[fx_px, 0.0, cx_px], [0.0, fy_px, cy_px], [0.0, 0.0, 1.0]])


def _rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def camera_rotation(tilt_rad: float, roll_rad: float = 0.0, yaw_rad: float = 0.0) -> np.ndarray:
    """Rotation camera -> vehicle, R_C^G of Nasir Eq 4 = Rx(phi + 180 deg).

    ``tilt_rad`` is phi, the forward tilt of the optical axis from the vertical.
    ``roll_rad`` (about the travel axis y) and ``yaw_rad`` (about z) perturb it, as
    vehicle vibration does; they are applied in the vehicle frame after the tilt.
    """
    return _rot_z(yaw_rad) @ _rot_y(roll_rad) @ _rot_x(tilt_rad + np.pi)


def camera_centre(height_m: float, x_m: float = 0.0, y_m: float = 0.0) -> np.ndarray:
    """Camera centre in the vehicle frame; Nasir Eq 5 uses y = -h_c tan(phi) (origin where
    the optical axis meets the ground); fieldeval puts the origin under the nozzle line."""
    return np.array([x_m, y_m, height_m], dtype=float)


def ground_to_image_homography(K: np.ndarray, R: np.ndarray, C: np.ndarray) -> np.ndarray:
    """3x3 H with [u, v, 1] ~ H [x, y, 1] for ground points (z = 0), from Eq 1-3.

    World -> camera is p_c = R^T (P - C), so M = K [R^T | -R^T C] and the z = 0 plane
    keeps the first, second and fourth columns.
    """
    Rt = R.T
    t = -Rt @ C
    return K @ np.column_stack([Rt[:, 0], Rt[:, 1], t])


def ground_to_pixel(x_m, y_m, K: np.ndarray, R: np.ndarray, C: np.ndarray):
    """Project ground points (arrays of x, y on z = 0) into the image: (u_px, v_px)."""
    H = ground_to_image_homography(K, R, C)
    pts = np.stack([np.asarray(x_m, float), np.asarray(y_m, float), np.ones(np.shape(x_m))])
    uvw = np.tensordot(H, pts, axes=1)
    return uvw[0] / uvw[2], uvw[1] / uvw[2]


def pixel_to_ground(u_px, v_px, K: np.ndarray, R: np.ndarray, C: np.ndarray):
    """Inverse pinhole model: intersect the ray through pixel (u, v) with the ground z = 0.

    Returns (x_m, y_m) in the frame of C and R. Pixels whose ray does not point down
    (above the horizon) give NaN.
    """
    u = np.asarray(u_px, float)
    v = np.asarray(v_px, float)
    rays_c = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones(u.shape)])
    rays = np.tensordot(R, rays_c, axes=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = np.where(rays[2] < 0, -C[2] / rays[2], np.nan)
    return C[0] + lam * rays[0], C[1] + lam * rays[1]


def pixel_per_mm_to_ground(u_px, v_px, pixels_per_mm: float, cx_px: float, cy_px: float,
                           x_m: float = 0.0, y_m: float = 0.0):
    """Zhou's conveyor model: a downward camera with a constant scale r_p (pixel per mm).

    The image's top edge is forward (+y), its right edge is +x.
    """
    scale_m = 1.0 / (pixels_per_mm * 1000.0)
    u = np.asarray(u_px, float)
    v = np.asarray(v_px, float)
    return x_m + (u - cx_px) * scale_m, y_m + (cy_px - v) * scale_m
