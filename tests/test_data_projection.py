import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sdm_jax.data import projection as pj


def test_world_to_camera_matches_row_vector_formula():
    rng = np.random.default_rng(0)
    R = Rotation.random(random_state=1).as_matrix()
    T = rng.normal(size=3)
    X = rng.normal(size=(5, 3, 7))
    cam = pj.world_to_camera(X, R, T)
    ref = np.stack([(X[f].T - T) @ R for f in range(5)]).transpose(0, 2, 1)  # README formula
    np.testing.assert_allclose(cam, ref, atol=1e-12)
    assert pj.world_to_camera(X[0], R, T).shape == (3, 7)


def test_perspective_known_values_and_distortion():
    X = np.array([[1.0, -2.0], [2.0, 0.5], [4.0, 5.0]])  # (3, P=2)
    uv = pj.perspective(X, f=[100.0, 200.0], c=[10.0, 20.0])
    np.testing.assert_allclose(uv, [[35.0, -30.0], [120.0, 40.0]])
    np.testing.assert_allclose(pj.perspective(X, [100, 200], [10, 20], [0, 0, 0], [0, 0]), uv)
    k, p = np.array([0.1, -0.02, 0.003]), np.array([0.001, -0.002])
    got = pj.perspective(X, [100, 200], [10, 20], k, p)
    for j in range(2):  # scalar transcription of 3d-pose-baseline's project_point_radial
        x, y = X[0, j] / X[2, j], X[1, j] / X[2, j]
        r2 = x * x + y * y
        rad = 1 + k[0] * r2 + k[1] * r2 ** 2 + k[2] * r2 ** 3
        tan = p[0] * y + p[1] * x
        xd = x * (rad + tan) + p[1] * r2
        yd = y * (rad + tan) + p[0] * r2
        np.testing.assert_allclose(got[:, j], [100 * xd + 10, 200 * yd + 20], rtol=1e-12)


def test_perspective_rejects_points_behind_camera():
    X = np.zeros((1, 3, 2))
    X[0, 2] = [1.0, -1.0]
    with pytest.raises(ValueError, match="behind"):
        pj.perspective(X, [1, 1], [0, 0])
    with pytest.raises(ValueError, match=r"\(F, 3, P\)"):
        pj.perspective(np.ones((1, 2, 3)), [1, 1], [0, 0])


def test_orbit_rotations_geometry():
    Q = pj.orbit_rotations(8)
    assert Q.shape == (8, 3, 3)
    np.testing.assert_allclose(Q @ Q.transpose(0, 2, 1), np.broadcast_to(np.eye(3), Q.shape),
                               atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(Q), 1.0)
    # image y points down: world up (+z) maps to -y at zero elevation, in every frame
    np.testing.assert_allclose(Q[:, :, 2], np.tile([0.0, -1.0, 0.0], (8, 1)), atol=1e-12)
    # frame i is at azimuth 360 i / N: the depth axis points from (cos a, sin a, 0) to the subject
    a = np.deg2rad(360 * np.arange(8) / 8)
    np.testing.assert_allclose(Q[:, 2], -np.stack([np.cos(a), np.sin(a), 0 * a], 1), atol=1e-12)
    np.testing.assert_allclose(pj.orbit_rotations(azimuth_deg=360 * np.arange(8) / 8), Q)
    up = pj.orbit_rotations(azimuth_deg=[0.0], elevation_deg=30.0)[0]
    assert up[2, 2] < 0   # camera above the subject looks down
    with pytest.raises(ValueError, match="entries for 3 frames"):
        pj.orbit_rotations(3, azimuth_deg=[0.0, 1.0])


def test_random_rotations_cover_the_circle_within_the_stated_ranges():
    Q = pj.random_rotations(4000, seed=3, elevation_deg=(-15.0, 30.0), roll_deg=(-10.0, 10.0))
    np.testing.assert_allclose(Q @ Q.transpose(0, 2, 1), np.broadcast_to(np.eye(3), Q.shape),
                               atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(Q), 1.0)
    # the depth axis points from the camera centre (ce ca, ce sa, se) to the subject
    el = np.degrees(np.arcsin(-Q[:, 2, 2]))
    az = np.degrees(np.arctan2(-Q[:, 2, 1], -Q[:, 2, 0])) % 360
    assert -15.0 <= el.min() < -14.0 and 29.0 < el.max() <= 30.0
    assert np.histogram(az, bins=8, range=(0, 360))[0].min() > 400       # about 500 per bin
    # roll: the angle of the world-up direction in the image, about -y
    up = Q[:, :2, 2]
    roll = np.degrees(np.arctan2(-up[:, 0], -up[:, 1]))
    assert -10.0 <= roll.min() < -9.5 and 9.5 < roll.max() <= 10.0
    # roll 0 and one elevation are orbit_rotations' cameras
    flat = pj.random_rotations(5, seed=1, elevation_deg=(20.0, 20.0), roll_deg=(0.0, 0.0))
    az = np.degrees(np.arctan2(-flat[:, 2, 1], -flat[:, 2, 0]))
    np.testing.assert_allclose(flat, pj.orbit_rotations(azimuth_deg=az, elevation_deg=20.0),
                               atol=1e-12)
    np.testing.assert_array_equal(pj.random_rotations(3, seed=7), pj.random_rotations(3, seed=7))
    with pytest.raises(ValueError, match="elevation_deg must be a range"):
        pj.random_rotations(3, elevation_deg=(30.0, -15.0))
    with pytest.raises(ValueError, match="roll_deg must be a range"):
        pj.random_rotations(3, roll_deg=(0.0, np.nan))


def test_orbit_orthographic_outputs():
    rng = np.random.default_rng(2)
    X = rng.normal(size=(12, 3, 15)) + np.array([5.0, -3.0, 1.0])[:, None]
    x2d, cam, Q = pj.orbit_orthographic(X)
    assert x2d.shape == (12, 2, 15) and cam.shape == (12, 3, 15)
    np.testing.assert_allclose(x2d, cam[:, :2])
    np.testing.assert_allclose(cam[:, :, 0], 0.0, atol=1e-12)  # root-centred
    Xc = X - X[:, :, :1]
    np.testing.assert_allclose(np.linalg.norm(cam, axis=1), np.linalg.norm(Xc, axis=1))
    np.testing.assert_allclose(cam, np.einsum("fij,fjp->fip", Q, Xc), atol=1e-12)
    # a quarter turn apart: the view at 90 degrees sees world -x as image x
    x2, _, _ = pj.orbit_orthographic(X[:2], azimuth_deg=[0.0, 90.0], root=None)
    np.testing.assert_allclose(x2[1, 0], -X[1, 0], atol=1e-12)
    np.testing.assert_allclose(x2[0, 0], X[0, 1], atol=1e-12)
    np.testing.assert_allclose(x2[:, 1], -X[:2, 2], atol=1e-12)


def test_noise_is_seeded_and_has_the_given_std():
    x = np.zeros((2000, 2, 15))
    a = pj.add_noise_2d(x, 5.0, seed=3)
    np.testing.assert_array_equal(a, pj.add_noise_2d(x, 5.0, seed=3))
    assert not np.allclose(a, pj.add_noise_2d(x, 5.0, seed=4))
    assert abs(a.std() - 5.0) < 0.05 and abs(a.mean()) < 0.05
    np.testing.assert_array_equal(pj.add_noise_2d(x + 1, 0.0), x + 1)
    with pytest.raises(ValueError, match="std"):
        pj.add_noise_2d(x, -1.0)
    with pytest.raises(ValueError, match=r"\(\.\.\., 2, P\)"):
        pj.add_noise_2d(np.zeros((3, 3, 4)), 1.0)


def test_random_placements_lie_within_the_stated_distance_and_angle():
    kw = {"distance_m": (4.0, 7.0), "off_axis_deg": 20.0}
    t = pj.random_placements(5000, seed=1, **kw)
    assert t.shape == (5000, 3)
    assert 4000 <= t[:, 2].min() and t[:, 2].max() <= 7000 and np.ptp(t[:, 2]) > 2900
    angle = np.rad2deg(np.arctan2(t[:, :2], t[:, 2:]))
    assert np.abs(angle).max() <= 20 + 1e-9 and np.abs(angle).max() > 19.5
    np.testing.assert_array_equal(t, pj.random_placements(5000, seed=1, **kw))   # seeded
    for bad in ({"distance_m": (0.0, 3.0)}, {"distance_m": (5.0, 4.0)}, {"off_axis_deg": 60.0},
                {"off_axis_deg": np.nan}):
        with pytest.raises(ValueError, match="distance_m|off_axis_deg"):
            pj.random_placements(3, **{**kw, **bad})


def test_perspective_views_are_the_pinhole_image_at_the_root_scale():
    """Against the pinhole projection (focal length = the root's depth, root at 0), and the
    orthographic view in the limit of a far camera on the axis."""
    rng = np.random.default_rng(0)
    X = rng.normal(0, 300, (6, 3, 15))
    X -= X[:, :, :1]
    t = pj.random_placements(6, seed=2, distance_m=(4.0, 7.0), off_axis_deg=20.0)
    x = pj.perspective_views(X, t)
    for f in range(6):
        d = t[f, 2]
        px = pj.perspective(X[f] + t[f][:, None], f=(d, d), c=(0.0, 0.0))
        np.testing.assert_allclose(x[f], px - px[:, :1], atol=1e-9)
    np.testing.assert_allclose(x[:, :, 0], 0.0, atol=1e-9)
    far = pj.perspective_views(X, np.tile([0.0, 0.0, 1e9], (6, 1)))
    np.testing.assert_allclose(far, X[:, :2], atol=1e-3)
    # near the camera a joint 300 mm closer is magnified: depth matters, unlike orthographic
    assert np.abs(x - X[:, :2]).mean() > 10
    with pytest.raises(ValueError, match="behind the camera"):
        pj.perspective_views(X, np.tile([0.0, 0.0, 100.0], (6, 1)))
    with pytest.raises(ValueError, match=r"root_cam must be \(F, 3\)"):
        pj.perspective_views(X, t[:2])


def test_fit_camera_dlt_recovers_a_known_camera():
    rng = np.random.default_rng(0)
    R0 = Rotation.random(random_state=1).as_matrix()
    t0 = np.array([0.1, -0.2, 5.0])
    K0 = np.array([[800.0, 0.5, 320.0], [0.0, 780.0, 240.0], [0.0, 0.0, 1.0]])
    X = rng.normal(size=(60, 3))
    uvw = (X @ R0.T + t0) @ K0.T
    uv = uvw[:, :2] / uvw[:, 2:]
    K, R, t, rms = pj.fit_camera_dlt(X, uv)
    np.testing.assert_allclose(K, K0, atol=1e-6)
    np.testing.assert_allclose(R, R0, atol=1e-9)
    np.testing.assert_allclose(t, t0, atol=1e-9)
    assert rms < 1e-8
    K, R, t, rms = pj.fit_camera_dlt(X, uv + rng.normal(scale=0.5, size=uv.shape))
    assert 0.2 < rms < 0.8 and np.abs(K[0, 0] - 800) < 20
    with pytest.raises(ValueError, match="N >= 6"):
        pj.fit_camera_dlt(X[:5], uv[:5])
