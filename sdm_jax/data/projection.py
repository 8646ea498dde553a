"""Cameras and projections that turn 3D mocap into 2D input (NumPy, float64).

Layout: 3D poses ``(F, 3, P)``, 2D poses ``(F, 2, P)`` (coordinates before joints). Camera
frame: x right, y down, z forward (depth), so pixel coordinates grow right and down.

* :func:`world_to_camera` / :func:`perspective`: the Human3.6M pinhole model with optional radial
  and tangential distortion (3d-pose-baseline's ``project_point_radial``).
* :func:`orbit_rotations` / :func:`orbit_orthographic`: the paper's CMU protocol, an orthographic
  camera circling the subject 360 degrees about the vertical (z) axis.
* :func:`add_noise_2d`: additive Gaussian noise of a given std, reproducible from a seed.
"""

from __future__ import annotations

import numpy as np

from sdm_jax._checks import as_array


def _poses(x, name: str, C: int) -> np.ndarray:
    arr = as_array(x, name, ndim=(2, 3)).astype(np.float64)
    if arr.shape[-2] != C:
        raise ValueError(f"{name} must have shape (F, {C}, P) (coordinates before joints), "
                         f"got {arr.shape}")
    return arr


def world_to_camera(points, R, T):
    """World -> camera frame: ``x_cam = R^T (x_world - T)``, per joint.

    ``R`` is the Human3.6M stored rotation (note the transpose: its *columns* are the camera
    axes in world coordinates) and ``T`` the camera centre in world coordinates, same unit as
    ``points``.

    Args:
      points: ``(F, 3, P)`` or ``(3, P)`` world coordinates.
      R: ``(3, 3)``.  T: ``(3,)``.
    Returns:
      same shape as ``points``, camera coordinates (z = depth).
    """
    X = _poses(points, "points", 3)
    R = as_array(R, "R", ndim=2).astype(np.float64)
    T = as_array(T, "T").astype(np.float64).reshape(-1)
    if R.shape != (3, 3) or T.shape != (3,):
        raise ValueError(f"R must be (3, 3) and T (3,), got {R.shape} and {T.shape}")
    return np.einsum("ji,...jp->...ip", R, X - T[:, None])


def perspective(points_cam, f, c, k=None, p=None, *, min_depth: float = 1e-9):
    """Pinhole projection to pixels, with optional distortion.

    With ``(x, y) = (X/Z, Y/Z)`` and ``r2 = x^2 + y^2``, distortion (when ``k`` or ``p`` is given)
    maps ``(x, y) <- (x, y)(1 + k1 r2 + k2 r2^2 + k3 r2^3 + p1 y + p2 x) + r2 (p2, p1)``
    (3d-pose-baseline's formula), then ``u = f_x x + c_x``, ``v = f_y y + c_y``.

    Args:
      points_cam: ``(F, 3, P)`` or ``(3, P)`` camera coordinates.
      f: ``(2,)`` focal lengths in px.  c: ``(2,)`` principal point in px.
      k: ``(3,)`` radial, p: ``(2,)`` tangential coefficients, or None for no distortion.
    Returns:
      ``(F, 2, P)`` or ``(2, P)`` pixels.
    Raises:
      ValueError if any point is not in front of the camera (depth <= min_depth).
    """
    X = _poses(points_cam, "points_cam", 3)
    f = as_array(f, "f").astype(np.float64).reshape(-1)
    c = as_array(c, "c").astype(np.float64).reshape(-1)
    if f.shape != (2,) or c.shape != (2,):
        raise ValueError(f"f and c must have 2 entries, got {f.shape} and {c.shape}")
    z = X[..., 2:3, :]
    if np.any(z <= min_depth):
        n = int(np.sum(z <= min_depth))
        raise ValueError(f"{n} point(s) are behind or on the camera plane (depth <= "
                         f"{min_depth}); check the world->camera transform (R transpose?)")
    xy = X[..., :2, :] / z
    if k is not None or p is not None:
        k = np.zeros(3) if k is None else as_array(k, "k").astype(np.float64).reshape(-1)
        p = np.zeros(2) if p is None else as_array(p, "p").astype(np.float64).reshape(-1)
        if k.shape != (3,) or p.shape != (2,):
            raise ValueError(f"k must have 3 and p 2 entries, got {k.shape} and {p.shape}")
        x, y = xy[..., 0, :], xy[..., 1, :]
        r2 = x * x + y * y
        radial = 1 + k[0] * r2 + k[1] * r2**2 + k[2] * r2**3 + p[0] * y + p[1] * x
        xy = np.stack([x * radial + r2 * p[1], y * radial + r2 * p[0]], axis=-2)
    return xy * f[:, None] + c[:, None]


def orbit_rotations(n_frames: int | None = None, azimuth_deg=None, *, elevation_deg: float = 0.0):
    """Rotations of an orthographic camera circling the vertical (z) axis.

    Frame ``i`` of ``n_frames`` is seen from azimuth ``360 * i / n_frames`` degrees unless
    ``azimuth_deg`` gives the angles. At azimuth ``a`` the camera sits at direction
    ``(cos a, sin a, 0)`` from the subject, looking at it, with image y pointing down (world -z)
    at zero elevation. A positive elevation raises the camera (looks down on the subject);
    ``elevation_deg`` is one angle or one per frame.

    Returns:
      ``(F, 3, 3)`` rotations whose rows are the camera x (right), y (down), z (depth) axes in
      world coordinates: ``x_cam = Q x_world``. ``det Q = +1``.
    """
    if azimuth_deg is None:
        if n_frames is None or int(n_frames) < 1:
            raise ValueError("give n_frames >= 1 or an azimuth_deg array")
        az = np.arange(int(n_frames)) * (2 * np.pi / int(n_frames))
    else:
        az = np.deg2rad(as_array(azimuth_deg, "azimuth_deg", ndim=(0, 1)).reshape(-1))
        if n_frames is not None and az.size != int(n_frames):
            raise ValueError(f"azimuth_deg has {az.size} entries for {n_frames} frames")
    el = np.broadcast_to(np.deg2rad(np.asarray(elevation_deg, np.float64)), az.shape)
    ca, sa, ce, se = np.cos(az), np.sin(az), np.cos(el), np.sin(el)
    zero = np.zeros_like(az)
    # Camera centre direction from the subject: (ce ca, ce sa, se); depth axis points back at it.
    z_ax = -np.stack([ce * ca, ce * sa, se], axis=-1)
    x_ax = np.stack([-sa, ca, zero], axis=-1)
    y_ax = np.cross(z_ax, x_ax)
    return np.stack([x_ax, y_ax, z_ax], axis=-2)


def orbit_orthographic(poses, azimuth_deg=None, *, elevation_deg: float = 0.0, root: int | None = 0):
    """The paper's CMU protocol: orthographic views from a camera circling the subject.

    Args:
      poses: ``(F, 3, P)`` world coordinates, z up.
      azimuth_deg: ``(F,)`` view angles in degrees; default ``360 * i / F`` for frame ``i``.
      root: joint subtracted per frame before rotating (so the outputs are root-centred);
        ``None`` rotates about the world origin.
    Returns:
      ``(x2d, x3d_cam, Q)``: ``(F, 2, P)`` image coordinates (x right, y down, same unit as the
      input), ``(F, 3, P)`` the same poses in the camera frame, ``(F, 3, 3)`` the rotations.
    """
    X = _poses(poses, "poses", 3)
    if X.ndim == 2:
        X = X[None]
    Q = orbit_rotations(X.shape[0], azimuth_deg, elevation_deg=elevation_deg)
    if root is not None:
        if not 0 <= int(root) < X.shape[2]:
            raise ValueError(f"root={root} out of range for {X.shape[2]} joints")
        X = X - X[:, :, int(root):int(root) + 1]
    cam = np.einsum("fij,fjp->fip", Q, X)
    return cam[:, :2].copy(), cam, Q


def random_rotations(n: int, seed: int = 0, *, elevation_deg=(-15.0, 30.0),
                     roll_deg=(-10.0, 10.0)) -> np.ndarray:
    """``(n, 3, 3)`` random camera rotations around a subject standing on the z-up floor.

    Azimuth uniform over the full circle, elevation and roll (a rotation of the image about the
    optical axis) uniform over the given ``(low, high)`` ranges in degrees; the rows are the
    camera axes in world coordinates, as :func:`orbit_rotations` (whose cameras are these with
    roll 0).
    """
    for name, r in (("elevation_deg", elevation_deg), ("roll_deg", roll_deg)):
        lo, hi = (float(v) for v in r)
        if not (np.isfinite(lo) and np.isfinite(hi) and lo <= hi):
            raise ValueError(f"{name} must be a range (low, high) with low <= high, got {r!r}")
    rng = np.random.default_rng(seed)
    az = rng.uniform(0.0, 360.0, n)
    el = rng.uniform(*elevation_deg, n)
    ro = np.deg2rad(rng.uniform(*roll_deg, n))
    c, s = np.cos(ro), np.sin(ro)
    roll = np.zeros((n, 3, 3))
    roll[:, 0, 0], roll[:, 0, 1], roll[:, 1, 0], roll[:, 1, 1], roll[:, 2, 2] = c, -s, s, c, 1.0
    return roll @ orbit_rotations(n, az, elevation_deg=el)


def random_placements(n: int, seed=0, *, distance_m, off_axis_deg: float) -> np.ndarray:
    """``(n, 3)`` random root positions in a pinhole camera's frame, in mm.

    The depth is uniform over ``distance_m`` (metres, ``(low, high)``) and the root's direction
    leaves the optical axis by up to ``off_axis_deg`` degrees horizontally and vertically (the
    subject anywhere in the middle of the image, not only at its centre), so the views hold
    the perspective effects of a real camera: depth-dependent scale within the body and the
    shear of an off-centre subject. ``seed``: anything ``np.random.default_rng`` takes. (The
    defaults of the virtual cameras are :func:`sdm_jax.protocols.build_virtual`'s and the
    fine-tuning recipe's.)
    """
    lo, hi = (float(v) for v in distance_m)
    if not (np.isfinite(lo) and np.isfinite(hi) and 0.0 < lo <= hi):
        raise ValueError(f"distance_m must be a range (low, high) with 0 < low <= high metres, "
                         f"got {distance_m!r}")
    off = float(off_axis_deg)
    if not (np.isfinite(off) and 0.0 <= off < 60.0):
        raise ValueError(f"off_axis_deg must be in [0, 60), got {off_axis_deg!r}")
    rng = np.random.default_rng(seed)
    depth = rng.uniform(lo, hi, n) * 1000.0
    tan = np.tan(np.deg2rad(rng.uniform(-off, off, (n, 2))))
    return np.concatenate([tan * depth[:, None], depth[:, None]], axis=1)


def perspective_views(points_cam, root_cam):
    """Pinhole images of root-centred camera-frame poses placed at ``root_cam``.

    Each pose is moved to its root position and projected with the focal length equal to the
    root's depth, so that 1 mm at the root's depth is 1 unit in the image (the scale of the
    orthographic views, :func:`orbit_orthographic`), and the root's image is moved to the
    origin.

    Args:
      points_cam: ``(F, 3, P)`` camera-frame poses, root at the origin (mm).
      root_cam: ``(F, 3)`` root positions in the camera frame (mm), depth > 0
        (:func:`random_placements`).
    Returns:
      ``(F, 2, P)`` image coordinates (x right, y down), root at 0.
    Raises:
      ValueError if a joint is not in front of the camera.
    """
    X = _poses(points_cam, "points_cam", 3)
    t = np.asarray(root_cam, np.float64)
    if X.ndim != 3 or t.shape != (X.shape[0], 3):
        raise ValueError(f"root_cam must be (F, 3) for points_cam {X.shape}, got {t.shape}")
    Y = X + t[:, :, None]
    depth = t[:, 2:3, None]
    if np.any(Y[:, 2] <= 0):
        raise ValueError("a joint lies behind the camera: place the poses further away")
    # the root's image is depth * t_xy / depth = t_xy
    return depth * Y[:, :2] / Y[:, 2:3] - t[:, :2, None]


def add_noise_2d(x2d, std: float, seed: int = 0):
    """``x2d + N(0, std^2)`` i.i.d. per coordinate; ``std`` in the units of ``x2d``.

    Args:
      x2d: ``(..., 2, P)``.  std: >= 0.  seed: NumPy ``default_rng`` seed (reproducible).
    """
    x = as_array(x2d, "x2d").astype(np.float64)
    if x.ndim < 2 or x.shape[-2] != 2:
        raise ValueError(f"x2d must have shape (..., 2, P), got {x.shape}")
    std = float(std)
    if not np.isfinite(std) or std < 0:
        raise ValueError(f"std must be a finite number >= 0, got {std}")
    return x + std * np.random.default_rng(seed).standard_normal(x.shape)




def fit_camera_dlt(points_world, pixels):
    """Calibrate a pinhole camera from 3D-2D correspondences (normalised DLT + RQ).

    Used for HumanEva-I, whose VideoPose3D files hold 3D and 2D but no calibration.

    Args:
      points_world: ``(N, 3)`` world points (N >= 6, not coplanar).  pixels: ``(N, 2)``.
    Returns:
      ``(K, R, t, rms)``: intrinsics ``(3, 3)`` with ``K[2, 2] = 1`` and positive focal lengths,
      rotation ``(3, 3)`` (det +1) and translation ``(3,)`` with ``x_cam = R x + t`` (points in
      front: z > 0), and the reprojection rms in px.
    """
    X = as_array(points_world, "points_world", ndim=2).astype(np.float64)
    u = as_array(pixels, "pixels", ndim=2).astype(np.float64)
    if X.shape[1] != 3 or u.shape != (X.shape[0], 2) or X.shape[0] < 6:
        raise ValueError(f"need (N, 3) points and (N, 2) pixels with N >= 6, got {X.shape} and "
                         f"{u.shape}")

    # Hartley normalisation keeps the homogeneous system well conditioned.
    def similarity(pts):
        mu = pts.mean(axis=0)
        s = np.sqrt(pts.shape[1]) / max(np.linalg.norm(pts - mu, axis=1).mean(), 1e-12)
        T = np.eye(pts.shape[1] + 1)
        T[:-1, :-1] *= s
        T[:-1, -1] = -s * mu
        return T

    T3, T2 = similarity(X), similarity(u)
    Xh = (T3 @ np.c_[X, np.ones(len(X))].T).T
    uh = (T2 @ np.c_[u, np.ones(len(u))].T).T
    zeros = np.zeros_like(Xh)
    A = np.concatenate([np.c_[Xh, zeros, -uh[:, :1] * Xh], np.c_[zeros, Xh, -uh[:, 1:2] * Xh]])
    P = np.linalg.svd(A, full_matrices=False)[2][-1].reshape(3, 4)
    P = np.linalg.inv(T2) @ P @ T3
    if np.linalg.det(P[:, :3]) < 0:
        P = -P
    from scipy.linalg import rq

    K, R = rq(P[:, :3])
    D = np.diag(np.sign(np.diag(K)))
    K, R = K @ D, D @ R
    t = np.linalg.solve(K, P[:, 3])
    K = K / K[2, 2]
    cam = X @ R.T + t
    if np.median(cam[:, 2]) < 0:
        raise ValueError("DLT fit puts the points behind the camera; the correspondences are "
                         "inconsistent")
    proj = cam @ K.T
    rms = float(np.sqrt(np.mean(np.sum((proj[:, :2] / proj[:, 2:3] - u) ** 2, axis=1))))
    return K, R, t, rms


__all__ = [
    "add_noise_2d",
    "fit_camera_dlt",
    "orbit_orthographic",
    "orbit_rotations",
    "perspective",
    "world_to_camera",
]
