"""Matplotlib pictures: 2D inputs beside 3D estimates seen from novel views (paper Fig. 5)."""

from __future__ import annotations

import numpy as np

from sdm_jax.skeletons import get_skeleton

COLOURS = {"L": "tab:blue", "R": "tab:red", "C": "0.3"}


def _limb_colour(skel, i, j):
    side = skel.sides[j] if skel.sides[j] != "C" else skel.sides[i]
    return COLOURS[side]


def draw_2d(ax, x2d, skeleton, *, invert_y=True, title=None, weights=None, limits=None):
    """Draw one 2D pose ``(2, P)`` with limbs coloured by side (left blue, right red).

    weights: optional ``(P,)``; joints of weight 0 (missing) are drawn hollow and their limbs
      thin and dashed, so a picture shows which joints the lift had to infer.
    limits: optional ``(xmin, xmax, ymin, ymax)`` (fixed axes, e.g. for animations).
    """
    skel = get_skeleton(skeleton)
    x2d = np.asarray(x2d)
    miss = np.zeros(x2d.shape[1], bool) if weights is None else np.asarray(weights) <= 0
    for i, j in skel.limbs:
        dashed = miss[i] or miss[j]
        ax.plot(x2d[0, [i, j]], x2d[1, [i, j]], color=_limb_colour(skel, i, j),
                lw=1 if dashed else 2, ls="--" if dashed else "-", alpha=0.5 if dashed else 1)
    ax.scatter(x2d[0, ~miss], x2d[1, ~miss], s=8, c="k", zorder=3)
    if miss.any():
        ax.scatter(x2d[0, miss], x2d[1, miss], s=14, facecolors="none", edgecolors="0.4",
                   zorder=3)
    ax.set_aspect("equal")
    if limits is not None:
        ax.set_xlim(limits[0], limits[1])
        ax.set_ylim(limits[2], limits[3])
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


def draw_3d_view(ax, pose_cam, skeleton, azimuth_deg, *, elevation_deg=10.0, gt=None, title=None,
                 half_width=None, fit_gt_scale=False):
    """Draw a camera-frame 3D pose ``(3, P)`` seen from a novel view (orthographic), optionally
    over a ground-truth pose ``(3, P)`` in grey (centred independently, never rotated).

    half_width: optional fixed half extent of the axes around the pose centre.
    fit_gt_scale: scale the ground truth to the estimate's size (ratio of their centred norms)
      instead of assuming one unit: a weak-perspective lift is in the 2D input's units.
    """
    Rv = view_rotation(azimuth_deg, elevation_deg)
    pose_cam = np.asarray(pose_cam, np.float64)
    if gt is not None:
        g = np.asarray(gt, np.float64)
        g = g - g.mean(axis=1, keepdims=True)
        if fit_gt_scale:
            p0 = pose_cam - pose_cam.mean(axis=1, keepdims=True)
            g = g * (np.linalg.norm(p0) / max(np.linalg.norm(g), 1e-12))
        g = Rv @ g
        skel = get_skeleton(skeleton)
        for i, j in skel.limbs:
            ax.plot(g[0, [i, j]], g[1, [i, j]], color="0.75", lw=3, zorder=1)
    p = Rv @ (pose_cam - pose_cam.mean(axis=1, keepdims=True))
    lim = None if half_width is None else (-half_width, half_width, -half_width, half_width)
    draw_2d(ax, p[:2], skeleton, title=title, limits=lim)


def figure_lifts(x2d, pose3d_camera, skeleton, *, frames=None, gt=None, views=(60.0, -90.0),
                 max_frames=6, titles=None, weights=None, fit_gt_scale=False):
    """A page of frames: the 2D input and the 3D estimate in two novel views (Fig. 5 analog).

    Args:
      x2d: ``(F, 2, P)``; pose3d_camera: ``(F, 3, P)``; gt: optional ``(F, 3, P)`` ground truth
        (camera frame), drawn in grey behind the estimate (the 3D panels' titles say so).
      fit_gt_scale: scale each ground-truth pose to its estimate's size (for a lift in pixels
        against a truth in mm); otherwise both must share one unit.
      frames: frame indices to show (default: ``max_frames`` spread evenly).
      views: azimuths (degrees) of the novel views about the camera's vertical axis.
      titles: one label per shown frame (default ``"frame i"``).
      weights: optional ``(F, P)`` joint weights; missing joints (0) are drawn hollow.
    Returns:
      a matplotlib Figure.
    """
    plt = _pyplot()
    x2d, pose3d_camera = np.asarray(x2d), np.asarray(pose3d_camera)
    F = x2d.shape[0]
    if frames is None:
        frames = np.linspace(0, F - 1, min(F, max_frames)).round().astype(int)
    n = len(frames)
    fig, axes = plt.subplots(n, 1 + len(views), figsize=(2.2 * (1 + len(views)), 2.2 * n),
                             squeeze=False)
    for r, f in enumerate(frames):
        t = titles[r] if titles is not None else f"frame {f}"
        draw_2d(axes[r, 0], x2d[f], skeleton, title=f"2D input, {t}",
                weights=None if weights is None else weights[f])
        for c, az in enumerate(views):
            draw_3d_view(axes[r, 1 + c], pose3d_camera[f], skeleton, az,
                         gt=None if gt is None else gt[f], fit_gt_scale=fit_gt_scale,
                         title=f"3D, view {az:+.0f} deg" + ("" if gt is None else
                                                            "\n(grey: ground truth)"))
    fig.tight_layout()
    return fig


def _pyplot():
    import os
    import sys

    import matplotlib

    # Agg only when nobody chose a backend: a notebook's inline backend (MPLBACKEND, or pyplot
    # already imported) must keep its figures
    if not os.environ.get("MPLBACKEND") and "matplotlib.pyplot" not in sys.modules:
        matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


ANIMATION_SUFFIXES = (".gif", ".mp4")


def animation_writer(suffix: str, fps: float):
    """A matplotlib writer for ``.gif`` (Pillow) or ``.mp4`` (ffmpeg); ``ValueError`` saying
    what to install when the needed one is missing."""
    from matplotlib import animation

    if suffix == ".gif":
        if not animation.writers.is_available("pillow"):
            raise ValueError("writing a .gif needs Pillow (pip install pillow); or write .mp4 "
                             "(needs ffmpeg) or a still picture (.png)")
        return animation.PillowWriter(fps=fps)
    if suffix == ".mp4":
        if not animation.writers.is_available("ffmpeg"):
            raise ValueError("writing an .mp4 needs the ffmpeg program on PATH; or write .gif "
                             "(needs Pillow) or a still picture (.png)")
        return animation.FFMpegWriter(fps=fps)
    raise ValueError(f"animations are written as {ANIMATION_SUFFIXES}, got {suffix!r}")


def _extent_2d(x2d, weights):
    """(xmin, xmax, ymin, ymax) covering every valid joint of every frame, with a margin."""
    x = np.asarray(x2d)
    m = np.ones(x.shape[::2], bool) if weights is None else np.asarray(weights) > 0
    xs, ys = x[:, 0][m], x[:, 1][m]
    pad = 0.08 * max(np.ptp(xs), np.ptp(ys), 1e-9)
    return xs.min() - pad, xs.max() + pad, ys.min() - pad, ys.max() + pad


TRAIL_KEYS = ("lwrist", "rwrist", "lankle", "rankle")


def _draw_trail(ax, poses_cam, skeleton, azimuth_deg, elevation_deg=10.0):
    """Paths of the wrists and ankles over ``poses_cam`` ``(n, 3, P)`` (oldest first), each
    pose centred on its own mean as :func:`draw_3d_view` draws it: how much the limbs shake."""
    skel = get_skeleton(skeleton)
    Rv = view_rotation(azimuth_deg, elevation_deg)
    p = np.einsum("ij,njp->nip", Rv, poses_cam - poses_cam.mean(axis=2, keepdims=True))
    for key in TRAIL_KEYS:
        if key in skel.keys:
            j = skel.keys.index(key)
            ax.plot(p[:, 0, j], p[:, 1, j], color=COLOURS[skel.sides[j]], lw=0.8, alpha=0.45)


def animate_lifts(path, x2d, pose3d_camera, skeleton, *, weights=None, views=(60.0, -90.0),
                  fps: float = 10.0, frames=None, titles=None, dpi: int = 80, trail: int = 0):
    """Write an animated ``.gif`` or ``.mp4``: per frame the 2D input and two novel 3D views.

    Args:
      path: output file (``.gif``: Pillow; ``.mp4``: ffmpeg).
      x2d: ``(F, 2, P)``; pose3d_camera: ``(F, 3, P)``; weights: optional ``(F, P)``.
      frames: indices to animate (default all); titles: per-frame labels (length F).
      trail: draw the paths of the wrists and ankles over the last ``trail`` animated frames
        in the 3D views (0: none), which shows a sequence's jitter at a glance.
    Returns:
      the path. Raises ``ValueError`` when the writer for the suffix is not installed.
    """
    from pathlib import Path

    from matplotlib import animation

    path = Path(path)
    writer = animation_writer(path.suffix.lower(), fps)
    plt = _pyplot()
    x2d, pose3d_camera = np.asarray(x2d), np.asarray(pose3d_camera)
    frames = np.arange(x2d.shape[0]) if frames is None else np.asarray(frames)
    lim2 = _extent_2d(x2d[frames], None if weights is None else np.asarray(weights)[frames])
    cen = pose3d_camera - pose3d_camera.mean(axis=2, keepdims=True)
    half = 1.1 * float(np.linalg.norm(cen[frames], axis=1).max())
    fig, axes = plt.subplots(1, 1 + len(views), figsize=(2.4 * (1 + len(views)), 2.6))
    order = {int(f): k for k, f in enumerate(frames)}
    trail = int(trail)
    if trail < 0:
        raise ValueError(f"trail must be >= 0 frames, got {trail}")

    def draw(f):
        for ax in axes:
            ax.cla()
        t = titles[f] if titles is not None else f"frame {f}"
        draw_2d(axes[0], x2d[f], skeleton, title=f"2D input, {t}", limits=lim2,
                weights=None if weights is None else weights[f])
        k = order[f]
        past = pose3d_camera[frames[max(0, k - trail):k + 1]] if trail > 0 else None
        for c, az in enumerate(views):
            if past is not None and past.shape[0] > 1:
                _draw_trail(axes[1 + c], past, skeleton, az)
            draw_3d_view(axes[1 + c], pose3d_camera[f], skeleton, az, half_width=half,
                         title=f"3D, view {az:+.0f} deg")
        return []

    anim = animation.FuncAnimation(fig, draw, frames=[int(f) for f in frames], blit=False)
    try:
        anim.save(str(path), writer=writer, dpi=dpi)
    finally:
        plt.close(fig)
    return path


STILL_SUFFIXES = (".png", ".pdf", ".svg", ".jpg", ".jpeg")


def save_poses_figure(path, poses, *, frames=None, max_frames: int = 6, fps: float = 10.0,
                      views=(60.0, -90.0), trail: int = 0):
    """Picture of a lifted-poses file (:class:`sdm_jax.io.PosesFile`): a still page of frames
    (``.png``, ``.pdf``, ``.svg``, ``.jpg``) or an animation of every frame (``.gif``, ``.mp4``;
    ``trail``: see :func:`animate_lifts`).

    Returns the path; ``ValueError`` for another suffix or a missing animation writer.
    """
    from pathlib import Path

    path = Path(path)
    suffix = path.suffix.lower()
    x2d, cam, w = poses.x2d_fcp, poses.pose3d_fcp, poses.weights
    labels = [f"id {i}" + (f" p{p}" if p else "") for i, p in zip(poses.frame_ids.tolist(),
                                                                  poses.person.tolist())]
    if suffix in ANIMATION_SUFFIXES:
        return animate_lifts(path, x2d, cam, poses.skeleton, weights=w, views=views, fps=fps,
                             frames=frames, titles=labels, trail=trail)
    if suffix not in STILL_SUFFIXES:
        raise ValueError(f"{path}: picture must end in one of "
                         f"{STILL_SUFFIXES + ANIMATION_SUFFIXES}")
    F = x2d.shape[0]
    if frames is None:
        frames = np.linspace(0, F - 1, min(F, max_frames)).round().astype(int)
    frames = np.asarray(frames)
    fig = figure_lifts(x2d, cam, poses.skeleton, frames=frames, views=views, weights=w,
                       titles=[labels[f] for f in frames])
    plt = _pyplot()
    try:
        fig.savefig(path, dpi=90)
    finally:
        plt.close(fig)
    return path
