"""Matplotlib pictures: 2D inputs beside 3D estimates seen from novel views (paper Fig. 5)."""

from __future__ import annotations

import numpy as np

from sdm_jax.skeletons import get_skeleton

COLOURS = {"L": "tab:blue", "R": "tab:red", "C": "0.3"}


def _limb_colour(skel, i, j):
    side = skel.sides[j] if skel.sides[j] != "C" else skel.sides[i]
    return COLOURS[side]


def draw_2d(ax, x2d, skeleton, *, invert_y=True, title=None):
    """Draw one 2D pose ``(2, P)`` with limbs coloured by side (left blue, right red)."""
    skel = get_skeleton(skeleton)
    for i, j in skel.limbs:
        ax.plot(x2d[0, [i, j]], x2d[1, [i, j]], color=_limb_colour(skel, i, j), lw=2)
    ax.scatter(x2d[0], x2d[1], s=8, c="k", zorder=3)
    ax.set_aspect("equal")
    if invert_y and not ax.yaxis_inverted():
        ax.invert_yaxis()
    ax.set_xticks([])
    ax.set_yticks([])
    if title:
        ax.set_title(title, fontsize=8)


def view_rotation(azimuth_deg, elevation_deg=10.0):
    """``(3, 3)`` rotation of a novel view of a camera-frame pose (x right, y down, z depth)."""
    a, e = np.deg2rad(azimuth_deg), np.deg2rad(elevation_deg)
    Ry = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    Rx = np.array([[1, 0, 0], [0, np.cos(e), -np.sin(e)], [0, np.sin(e), np.cos(e)]])
    return Rx @ Ry


def draw_3d_view(ax, pose_cam, skeleton, azimuth_deg, *, elevation_deg=10.0, gt=None, title=None):
    """Draw a camera-frame 3D pose ``(3, P)`` seen from a novel view (orthographic), optionally
    over a ground-truth pose in grey."""
    Rv = view_rotation(azimuth_deg, elevation_deg)
    if gt is not None:
        g = Rv @ (gt - gt.mean(axis=1, keepdims=True))
        skel = get_skeleton(skeleton)
        for i, j in skel.limbs:
            ax.plot(g[0, [i, j]], g[1, [i, j]], color="0.75", lw=3, zorder=1)
    p = Rv @ (pose_cam - pose_cam.mean(axis=1, keepdims=True))
    draw_2d(ax, p[:2], skeleton, title=title)


def figure_lifts(x2d, pose3d_camera, skeleton, *, frames=None, gt=None, views=(60.0, -90.0),
                 max_frames=6, titles=None):
    """A page of frames: the 2D input and the 3D estimate in two novel views (Fig. 5 analog).

    Args:
      x2d: ``(F, 2, P)``; pose3d_camera: ``(F, 3, P)``; gt: optional ``(F, 3, P)`` ground truth
        (camera frame), drawn in grey behind the estimate.
    Returns:
      a matplotlib Figure.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    F = x2d.shape[0]
    if frames is None:
        frames = np.linspace(0, F - 1, min(F, max_frames)).round().astype(int)
    n = len(frames)
    fig, axes = plt.subplots(n, 1 + len(views), figsize=(2.2 * (1 + len(views)), 2.2 * n),
                             squeeze=False)
    for r, f in enumerate(frames):
        t = titles[r] if titles is not None else f"frame {f}"
        draw_2d(axes[r, 0], x2d[f], skeleton, title=f"2D input, {t}")
        for c, az in enumerate(views):
            draw_3d_view(axes[r, 1 + c], pose3d_camera[f], skeleton, az,
                         gt=None if gt is None else gt[f], title=f"3D, view {az:+.0f} deg")
    fig.tight_layout()
    return fig
