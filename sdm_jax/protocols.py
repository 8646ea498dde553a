"""The paper's three evaluation protocols (the ``sdm eval`` command is in ``sdm_jax.cli.eval``).

* **Human3.6M** (:func:`build_h36m`): test subject S9 (and S11 when the file has it, or any
  ``subjects`` given), all 15 actions with sub-takes merged by name, 10 Hz, ``h36m17``. Input =
  ground-truth 2D pixels by perspective projection into each camera (all four by default);
  ground truth = camera-frame 3D, root-centred.
* **HumanEva-I** (:func:`build_humaneva`): ``Validate/S1..S3``, Walking and Jog, camera C1,
  ``humaneva15``. Input = the file's ground-truth 2D. The files carry no calibration, so the
  camera of each subject is recovered by a DLT fit of its 3D-2D pairs (about 1 px rms); ground
  truth = camera-frame 3D from that fit, root-centred.
* **CMU** (:func:`build_cmu`): the ``test/`` split, ``cmu15``; 2D from an orthographic camera
  circling the subject (frame ``i`` of a sequence of ``N`` at azimuth ``360 i / N`` degrees),
  optional Gaussian 2D noise; ground truth = the camera-frame 3D, root-centred.
* **Virtual cameras** (:func:`build_virtual`): any of the three datasets' 3D poses seen by
  random orthographic cameras (azimuth over the full circle, elevation and roll from stated
  ranges); no dataset calibration is used. Training 2D from 3D mocap alone, and test views a
  model was never trained with.

:func:`evaluate` lifts the 2D with :func:`sdm_jax.lift.lift`, root-centres prediction and ground
truth at the pelvis, and reports PA-MPJPE, N-MPJPE and MPJPE in mm, per action and per joint.
Weak-perspective lifting recovers 3D only up to scale: PA- and N-MPJPE are scale-free; MPJPE
converts the prediction (in the input's 2D units) to mm with the true root depth over the focal
length (``Z_root / f``), the usual oracle for pixel input (1 for CMU's orthographic mm input).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sdm_jax import metrics
from sdm_jax.augment import mirror as mirror_poses
from sdm_jax.augment import random_definition_maps
from sdm_jax.data import cmu as cmu_data
from sdm_jax.data import h36m as h36m_data
from sdm_jax.data import humaneva as he_data
from sdm_jax.data.projection import (
    add_noise_2d,
    fit_camera_dlt,
    orbit_orthographic,
    perspective_views,
    random_placements,
    random_rotations,
)
from sdm_jax.dictionary import DEFAULT_INIT, resolve_hyperparameters
from sdm_jax.skeletons import convert, get_skeleton

PROTOCOLS = ("h36m", "humaneva", "cmu")
CDF_THRESHOLDS_MM = tuple(range(0, 301, 10))


@dataclass(frozen=True)
class ProtocolSet:
    """A test set ready for lifting (all arrays share the frame axis F).

    Attributes:
      name: ``"h36m"``, ``"humaneva"`` or ``"cmu"``.  skeleton: joint set.
      x2d: ``(F, 2, P)`` input 2D (pixels; mm for CMU).
      gt3d: ``(F, 3, P)`` ground truth in the camera frame (x right, y down, z depth), mm,
        root-centred.
      mm_per_unit: ``(F,)`` mm per input 2D unit at the subject (``Z_root / f``; 1 for CMU).
      actions, keys, views: ``(F,)`` labels: action, sequence key, camera.
      settings: how the set was built (JSON-serialisable).
    """

    name: str
    skeleton: str
    x2d: np.ndarray
    gt3d: np.ndarray
    mm_per_unit: np.ndarray
    actions: np.ndarray
    keys: np.ndarray
    views: np.ndarray
    settings: dict = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        return int(self.x2d.shape[0])

    def take(self, idx) -> ProtocolSet:
        """The subset of frames ``idx``."""
        idx = np.asarray(idx)
        return ProtocolSet(self.name, self.skeleton, self.x2d[idx], self.gt3d[idx],
                           self.mm_per_unit[idx], self.actions[idx], self.keys[idx],
                           self.views[idx], dict(self.settings))


def _root_centre(X, root: int = 0):
    return X - X[:, :, root:root + 1]


def _stride(stride) -> int:
    if isinstance(stride, bool) or int(stride) != stride or int(stride) < 1:
        raise ValueError(f"stride must be a positive integer, got {stride!r}")
    return int(stride)


def _assemble(name, skeleton, parts, settings, max_frames) -> ProtocolSet:
    if not parts:
        raise ValueError(f"{name}: the selection is empty (no frames)")
    cat = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    ps = ProtocolSet(name=name, skeleton=skeleton, x2d=cat["x2d"], gt3d=cat["gt3d"],
                     mm_per_unit=cat["mm"], actions=cat["action"], keys=cat["key"],
                     views=cat["view"], settings=settings)
    if max_frames is not None:
        m = int(max_frames)
        if m < 1:
            raise ValueError(f"max_frames must be >= 1, got {max_frames!r}")
        if m < ps.num_frames:  # evenly spaced, so every action keeps its share
            ps = ps.take(np.unique(np.linspace(0, ps.num_frames - 1, m).round().astype(int)))
    ps.settings["frames"] = ps.num_frames
    return ps


def _labels(n, value):
    return np.full(n, value, dtype=object)


# -- Human3.6M ----------------------------------------------------------------------------------
def _camera_selection(cams, views):
    if views is None:
        return list(cams)
    out = []
    for v in views:
        s = str(v)
        match = [c for c in cams if c.name == s]
        if not match and s.isdigit() and 1 <= int(s) <= len(cams):
            match = [cams[int(s) - 1]]
        if not match:
            raise ValueError(f"unknown camera {v!r}; use 1..{len(cams)} or one of "
                             f"{[c.name for c in cams]}")
        out += match
    return out


def build_h36m(data, cameras=None, *, subjects=None, actions=None, views=None, stride: int = 1,
               max_frames: int | None = None, distort: bool = False,
               allow_pickle: bool = False) -> ProtocolSet:
    """Human3.6M test set.

    Args:
      data: any file :func:`sdm_jax.data.h36m.load_positions` reads.
      cameras: ``cameras.h5``; default the one next to ``data``.
      subjects: default the test subjects S9 and S11 that the file holds.
      actions: merged action names; default all 15.
      views: cameras as 1..4 or ids (``"54138969"``); default all four.
      stride: keep every ``stride``-th 10 Hz frame of each sequence.
      max_frames: then keep at most this many frames, evenly spaced.
      distort: apply lens distortion in the projection (the usual protocol does not).
    """
    data = Path(data)
    cameras = Path(cameras) if cameras is not None else (data if data.is_dir() else
                                                         data.parent) / "cameras.h5"
    cams = h36m_data.load_cameras(cameras)
    if subjects is None:
        have = {k.split("/")[0] for k in h36m_data.load_positions(data, allow_pickle=allow_pickle)}
        subjects = [s for s in ("S9", "S11") if s in have]
        if not subjects:
            raise ValueError(f"{data}: holds neither S9 nor S11 (it has {sorted(have)}); pass "
                             "the subjects to test on explicitly")
    seqs = h36m_data.load_sequences(data, subjects=subjects, actions=actions,
                                    allow_pickle=allow_pickle)
    st = _stride(stride)
    parts = []
    for seq in seqs:
        if seq.subject not in cams:
            raise ValueError(f"{cameras}: no cameras for subject {seq.subject} (has "
                             f"{sorted(cams)})")
        world = seq.positions[::st]
        for cam in _camera_selection(cams[seq.subject], views):
            c3 = cam.world_to_camera(world) * 1000.0
            pix = cam.project(world, distort=distort)
            n = world.shape[0]
            parts.append({"x2d": pix, "gt3d": _root_centre(c3), "mm": c3[:, 2, 0] / cam.f.mean(),
                          "action": _labels(n, seq.action), "key": _labels(n, seq.key),
                          "view": _labels(n, cam.name)})
    settings = {"protocol": "h36m", "data": str(data), "cameras": str(cameras),
                "subjects": sorted(set(subjects)), "actions": sorted({s.action for s in seqs}),
                "views": None if views is None else [str(v) for v in views],
                "fps": 10.0 / st, "stride": st, "max_frames": max_frames, "distort": distort,
                "sequences": len(seqs)}
    return _assemble("h36m", "h36m17", parts, settings, max_frames)


# -- HumanEva-I ---------------------------------------------------------------------------------
def build_humaneva(data, data2d=None, *, subjects=("Validate/S1", "Validate/S2", "Validate/S3"),
                   actions=("Walking", "Jog"), camera: int = 0, stride: int = 1,
                   max_frames: int | None = None, allow_pickle: bool = False) -> ProtocolSet:
    """HumanEva-I test set (pickled VideoPose3D files: ``allow_pickle=True`` is required).

    Args:
      data: ``data_3d_humaneva15.npz``.  data2d: ``data_2d_humaneva15_gt.npz``; default next to it.
      camera: 0, 1, 2 for C1, C2, C3 (the single-view protocol uses C1).
    """
    data = Path(data)
    data2d = Path(data2d) if data2d is not None else data.with_name("data_2d_humaneva15_gt.npz")
    if int(camera) not in (0, 1, 2):
        raise ValueError(f"camera must be 0, 1 or 2 (C1..C3), got {camera!r}")
    pos3 = he_data.load_positions_3d(data, allow_pickle=allow_pickle)
    pos2 = he_data.load_positions_2d(data2d, allow_pickle=allow_pickle)
    seqs = he_data.load_sequences(data, subjects=subjects, actions=actions,
                                  allow_pickle=allow_pickle)
    st = _stride(stride)
    calib, parts = {}, []
    for seq in seqs:
        if seq.key not in pos2:
            raise ValueError(f"{data2d}: no 2D for {seq.key!r}")
        if seq.subject not in calib:  # one camera per subject from all its frames
            ks = [k for k in pos3 if k.startswith(seq.subject + "/") and k in pos2]
            X = np.concatenate([pos3[k].reshape(-1, 3) for k in ks])
            u = np.concatenate([pos2[k][int(camera)].reshape(-1, 2) for k in ks])
            calib[seq.subject] = fit_camera_dlt(X, u)
        K, R, t, _ = calib[seq.subject]
        x2d = np.swapaxes(pos2[seq.key][int(camera)], 1, 2)[::st].astype(np.float64)
        if x2d.shape[0] != seq.positions[::st].shape[0]:
            raise ValueError(f"{seq.key}: 2D and 3D frame counts differ")
        c3 = (np.einsum("ij,fjp->fip", R, seq.positions[::st]) + t[:, None]) * 1000.0
        n = x2d.shape[0]
        parts.append({"x2d": x2d, "gt3d": _root_centre(c3),
                      "mm": c3[:, 2, 0] / (0.5 * (K[0, 0] + K[1, 1])),
                      "action": _labels(n, seq.action), "key": _labels(n, seq.key),
                      "view": _labels(n, he_data.CAMERAS[int(camera)])})
    settings = {"protocol": "humaneva", "data": str(data), "data2d": str(data2d),
                "subjects": list(subjects), "actions": list(actions),
                "camera": he_data.CAMERAS[int(camera)], "stride": st, "max_frames": max_frames,
                "sequences": len(seqs),
                "dlt_rms_px": {s: round(c[3], 3) for s, c in sorted(calib.items())}}
    return _assemble("humaneva", "humaneva15", parts, settings, max_frames)


# -- CMU ----------------------------------------------------------------------------------------
def build_cmu(data, *, split: str = "test", actions=None, stride: int = 1,
              max_frames: int | None = None, noise_std: float = 0.0, seed: int = 0,
              elevation_deg: float = 0.0) -> ProtocolSet:
    """CMU test set: orthographic views from a camera circling each sequence once.

    Args:
      data: ``positions_3d.npz`` (its ``joints.json`` next to it is used when present).
      stride: keep every ``stride``-th frame (about 120 Hz) before placing the views.
      noise_std: std of additive Gaussian 2D noise, in mm (the 2D unit here).
    """
    seqs = cmu_data.load_sequences(data, split=split, actions=actions)
    st = _stride(stride)
    parts = []
    for i, seq in enumerate(seqs):
        X = seq.positions[::st] * 1000.0
        x2d, cam, _ = orbit_orthographic(X, elevation_deg=elevation_deg)
        if noise_std:
            x2d = add_noise_2d(x2d, noise_std, seed=seed + i)
        n = X.shape[0]
        parts.append({"x2d": x2d, "gt3d": cam, "mm": np.ones(n),
                      "action": _labels(n, seq.action), "key": _labels(n, seq.key),
                      "view": _labels(n, "orbit")})
    settings = {"protocol": "cmu", "data": str(data), "split": split,
                "actions": sorted({s.action for s in seqs}), "stride": st,
                "max_frames": max_frames, "noise_std_mm": float(noise_std), "seed": int(seed),
                "elevation_deg": float(elevation_deg), "sequences": len(seqs),
                "camera": "orthographic, azimuth 360*i/N per sequence"}
    return _assemble("cmu", "cmu15", parts, settings, max_frames)


# -- virtual cameras ----------------------------------------------------------------------------
#: The ranges :func:`build_virtual` draws its cameras' elevation and roll from (degrees).
VIRTUAL_ELEVATION_DEG = (-15.0, 30.0)
VIRTUAL_ROLL_DEG = (-10.0, 10.0)
#: How far the root of a perspective virtual view may sit off the optical axis, in degrees.
VIRTUAL_OFF_AXIS_DEG = 20.0
_SKELETONS = {"h36m": "h36m17", "humaneva": "humaneva15", "cmu": "cmu15"}
_DEFAULT_SUBJECTS = {"h36m": ("S9", "S11"),
                     "humaneva": ("Validate/S1", "Validate/S2", "Validate/S3"), "cmu": ("test",)}


def _sequences(name, data, subjects, actions, allow_pickle):
    if name == "h36m":
        seqs = h36m_data.load_sequences(data, subjects=list(subjects), actions=actions,
                                        allow_pickle=allow_pickle)
    elif name == "humaneva":
        seqs = he_data.load_sequences(data, subjects=list(subjects), actions=actions,
                                      allow_pickle=allow_pickle)
    else:
        seqs = [q for split in subjects
                for q in cmu_data.load_sequences(data, split=split, actions=actions)]
    if not seqs:
        raise ValueError(f"{data}: no {name} sequences of {list(subjects)}"
                         + (f" with actions {list(actions)}" if actions else ""))
    return seqs


def build_virtual(name: str, data, *, subjects=None, actions=None, views_per_pose: int = 4,
                  seed: int = 0, elevation_deg=VIRTUAL_ELEVATION_DEG,
                  roll_deg=VIRTUAL_ROLL_DEG, noise_std: float = 0.0, stride: int = 1,
                  max_frames: int | None = None, allow_pickle: bool = False,
                  jitter_definitions: bool = False, distance_m=None,
                  off_axis_deg: float = VIRTUAL_OFF_AXIS_DEG,
                  mirror: bool = False) -> ProtocolSet:
    """A dataset's 3D poses seen by random virtual cameras (no calibration used).

    Every pose is seen ``views_per_pose`` times, each time by its own camera
    (:func:`~sdm_jax.data.projection.random_rotations`: azimuth uniform over 360 degrees,
    elevation and roll uniform over the given ranges): orthographic by default, or a pinhole
    camera at a random distance with the subject off the optical axis (``distance_m``).

    Args:
      name: ``"h36m"``, ``"humaneva"`` or ``"cmu"`` (the 3D file's dataset).
      data: its 3D file (``positions_3d_10hz.npz``, ``data_3d_humaneva15.npz`` with
        ``allow_pickle=True``, CMU ``positions_3d.npz``).
      subjects: subjects (CMU: splits); default the protocol's test subjects.
      actions: merged action names to keep; default all.
      noise_std: std of Gaussian 2D noise in mm (the 2D unit here).
      stride: keep every ``stride``-th frame of each sequence; max_frames: then at most this
        many frames, evenly spaced.
      jitter_definitions: each view also moves the joints to a random joint definition
        (:func:`sdm_jax.augment.random_definition_maps`; ``cmu15`` and ``humaneva15`` only), in
        its 2D and its 3D alike.
      distance_m: ``(low, high)`` camera distance in metres for perspective views
        (:func:`~sdm_jax.data.projection.random_placements`, the root up to ``off_axis_deg``
        off the optical axis in x and y; images scaled so 1 mm at the root's depth is 1 unit,
        :func:`~sdm_jax.data.projection.perspective_views`); ``None``: orthographic.
      mirror: each view shows the pose's mirror image (:func:`sdm_jax.augment.mirror`) with
        probability 1/2, in its 2D and its 3D alike.
    Returns:
      :class:`ProtocolSet` named ``name``: ``x2d (F, 2, P)`` in mm (at the root's depth for
      perspective views), root at 0; ``gt3d`` the camera-frame mm, root-centred,
      ``mm_per_unit`` 1, ``views`` ``"virtual"``.
    """
    if name not in _SKELETONS:
        raise ValueError(f"unknown protocol {name!r}; choose one of {PROTOCOLS}")
    if isinstance(views_per_pose, bool) or int(views_per_pose) != views_per_pose or \
            int(views_per_pose) < 1:
        raise ValueError(f"views_per_pose must be a positive integer, got {views_per_pose!r}")
    subjects = _DEFAULT_SUBJECTS[name] if subjects is None else (
        [subjects] if isinstance(subjects, str) else list(subjects))
    st = _stride(stride)
    seqs = _sequences(name, data, subjects, actions, allow_pickle)
    n_poses = sum(q.positions[::st].shape[0] for q in seqs)
    Q = random_rotations(n_poses * int(views_per_pose), seed, elevation_deg=elevation_deg,
                         roll_deg=roll_deg).reshape(int(views_per_pose), n_poses, 3, 3)
    if jitter_definitions:
        P = get_skeleton(_SKELETONS[name]).num_joints
        M = random_definition_maps(n_poses * int(views_per_pose), skeleton=_SKELETONS[name],
                                   seed=np.random.default_rng([int(seed), 1]))
        M = M.reshape(int(views_per_pose), n_poses, P, P)
    if distance_m is not None:
        T = random_placements(n_poses * int(views_per_pose), np.random.default_rng([int(seed), 2]),
                              distance_m=distance_m, off_axis_deg=off_axis_deg)
        T = T.reshape(int(views_per_pose), n_poses, 3)
    if mirror:
        flip = np.random.default_rng([int(seed), 3]).random(
            (int(views_per_pose), n_poses)) < 0.5
    parts, at = [], 0
    for i, seq in enumerate(seqs):
        X = seq.positions[::st] * 1000.0
        n = X.shape[0]
        for v in range(int(views_per_pose)):
            Xv = np.einsum("fjp,fcp->fcj", M[v, at:at + n], X) if jitter_definitions else X
            if mirror:
                Xv = np.where(flip[v, at:at + n, None, None],
                              mirror_poses(Xv, _SKELETONS[name]), Xv)
            cam = np.einsum("fij,fjp->fip", Q[v, at:at + n], _root_centre(Xv))
            x2d = (cam[:, :2].copy() if distance_m is None else
                   perspective_views(cam, T[v, at:at + n]))
            if noise_std:
                x2d = add_noise_2d(x2d, noise_std, seed=seed + 7919 * (i * views_per_pose + v))
            parts.append({"x2d": x2d, "gt3d": cam, "mm": np.ones(n),
                          "action": _labels(n, seq.action), "key": _labels(n, seq.key),
                          "view": _labels(n, "virtual")})
        at += n
    settings = {"protocol": name, "data": str(data), "subjects": [str(x) for x in subjects],
                "actions": sorted({q.action for q in seqs}), "stride": st,
                "max_frames": max_frames, "sequences": len(seqs),
                "camera": ("virtual orthographic" if distance_m is None else
                           "virtual perspective"),
                "distance_m": None if distance_m is None else [float(v) for v in distance_m],
                "off_axis_deg": None if distance_m is None else float(off_axis_deg),
                "views_per_pose": int(views_per_pose),
                "seed": int(seed), "elevation_deg": [float(v) for v in elevation_deg],
                "roll_deg": [float(v) for v in roll_deg], "noise_std_mm": float(noise_std),
                "jitter_definitions": bool(jitter_definitions), "mirror": bool(mirror)}
    return _assemble(name, _SKELETONS[name], parts, settings, max_frames)


def build_protocol(name: str, data, **kwargs) -> ProtocolSet:
    """Dispatch to :func:`build_h36m`, :func:`build_humaneva` or :func:`build_cmu`."""
    builders = {"h36m": build_h36m, "humaneva": build_humaneva, "cmu": build_cmu}
    if name not in builders:
        raise ValueError(f"unknown protocol {name!r}; choose one of {PROTOCOLS}")
    return builders[name](data, **kwargs)


# -- evaluation ---------------------------------------------------------------------------------
def _to_dictionary_skeleton(ps: ProtocolSet, dictionary):
    sk = dictionary.skeleton
    if sk in (ps.skeleton, "unknown"):
        if dictionary.num_joints != ps.x2d.shape[2]:
            raise ValueError(f"dictionary has {dictionary.num_joints} joints, the {ps.name} "
                             f"protocol {ps.x2d.shape[2]} ({ps.skeleton})")
        return ps.x2d, ps.gt3d, get_skeleton(ps.skeleton)
    try:
        return convert(ps.x2d, ps.skeleton, sk), convert(ps.gt3d, ps.skeleton, sk), \
            get_skeleton(sk)
    except ValueError as exc:
        raise ValueError(f"dictionary skeleton {sk!r} does not fit the {ps.name} protocol "
                         f"({ps.skeleton}): {exc}") from None


def evaluate(protocol, dictionary, method: str = "sdm", alpha: float | None = None,
             beta: float | None = None, init=DEFAULT_INIT, *, progress: bool = False,
             lift_options: dict | None = None, return_per_frame: bool = False,
             **build_options) -> dict:
    """Lift a protocol's 2D and score it against the ground truth.

    Args:
      protocol: a :class:`ProtocolSet`, or a protocol name with ``build_options`` (``data=...``,
        ``stride=...``, ``max_frames=...``, ...) passed to :func:`build_protocol`.
      dictionary: :class:`sdm_jax.dictionary.Dictionary`; a different skeleton is converted to
        when the joints correspond (for example the cmu15 default on Human3.6M).
      method, alpha, beta, init: passed to :func:`sdm_jax.lift.lift`; ``alpha`` / ``beta``
        ``None`` are the dictionary's recorded values, else the package defaults
        (:func:`sdm_jax.dictionary.resolve_hyperparameters`); ``init`` defaults to
        :data:`~sdm_jax.dictionary.DEFAULT_INIT`.
      lift_options: further keyword arguments of ``lift`` (``max_iter``, ``tol``, ...).
      return_per_frame: add ``"per_frame"`` NumPy arrays (not JSON-serialisable).
    Returns:
      dict with ``pa_mpjpe_mm``, ``n_mpjpe_mm``, ``mpjpe_mm`` (means over frames),
      ``action_average`` (mean of the per-action means, the paper's "Average"), ``per_action``,
      ``per_joint``, ``cdf``, ``frames``, ``converged_fraction``, ``mean_iterations``,
      ``settings`` and ``wall_time_s``.
    """
    from sdm_jax.lift import (  # late: lift pulls in the solver stack
        LiftOptions,
        lift,
        resolved_bone_prior,
        uses_depth_order,
        uses_flip_average,
    )

    t0 = time.perf_counter()
    if isinstance(protocol, str):
        ps = build_protocol(protocol, **build_options)
    elif isinstance(protocol, ProtocolSet):
        if build_options:
            raise ValueError(f"build options {sorted(build_options)} apply only when protocol is "
                             "a name")
        ps = protocol
    else:
        raise ValueError(f"protocol must be a ProtocolSet or one of {PROTOCOLS}")  # noqa: TRY004
    x2d, gt, sk = _to_dictionary_skeleton(ps, dictionary)
    recorded = dictionary.hyperparameters["source"]
    source = {0: recorded, 1: f"one given, the other: {recorded}", 2: "given"}[
        (alpha is not None) + (beta is not None)]
    alpha, beta = resolve_hyperparameters(dictionary, alpha, beta)
    t_lift = time.perf_counter()
    # a sequence is one person: the bone prior's proportions are estimated per sequence
    opts = lift_options or {}
    # a keyword wins over an `options` object, as in lift
    base = opts.get("options") or LiftOptions()
    prior = resolved_bone_prior(opts.get("bone_prior", base.bone_prior), dictionary, method)
    groups = ps.keys if isinstance(prior, str) and prior == "sequence" else None
    res = lift(x2d, dictionary, alpha=alpha, beta=beta, method=method, init=init,
               progress=progress, bone_groups=groups, **(lift_options or {}))
    t_lift = time.perf_counter() - t_lift
    root = sk.root
    pred = _root_centre(np.asarray(res.pose3d_camera, np.float64), root)
    pred_mm = pred * ps.mm_per_unit[:, None, None]
    gt = _root_centre(gt, root)
    pj = {"pa_mpjpe_mm": np.asarray(metrics.per_joint_pa_mpjpe(pred, gt), np.float64),
          "n_mpjpe_mm": np.asarray(metrics.per_joint_n_mpjpe(pred, gt), np.float64),
          "mpjpe_mm": np.asarray(metrics.per_joint_mpjpe(pred_mm, gt), np.float64)}
    frame = {k: v.mean(axis=1) for k, v in pj.items()}
    per_action = {}
    for act in dict.fromkeys(ps.actions):
        sel = ps.actions == act
        per_action[str(act)] = {k: float(v[sel].mean()) for k, v in frame.items()}
        per_action[str(act)]["frames"] = int(sel.sum())
    out = {k: float(v.mean()) for k, v in frame.items()}
    out.update({
        "action_average": {k: float(np.mean([a[k] for a in per_action.values()]))
                           for k in frame},
        "per_action": per_action,
        "per_joint": {k: dict(zip(sk.joint_names, map(float, v.mean(axis=0)), strict=True))
                      for k, v in pj.items()},
        "cdf": {"thresholds_mm": list(CDF_THRESHOLDS_MM),
                "pa_mpjpe": np.asarray(metrics.error_cdf(frame["pa_mpjpe_mm"],
                                                         np.array(CDF_THRESHOLDS_MM, float)),
                                       np.float64).round(6).tolist()},
        "frames": ps.num_frames,
        "converged_fraction": float(np.mean(res.converged)),
        "mean_iterations": float(np.mean(res.iterations)),
        "settings": {**ps.settings, "method": method, "alpha": float(alpha), "beta": float(beta),
                     "hyperparameters_source": source,
                     "init": init if isinstance(init, str) else "given cameras",
                     "dictionary": repr(dictionary),
                     "dictionary_skeleton": dictionary.skeleton, "eval_skeleton": sk.name,
                     "lift_options": dict(lift_options or {}),
                     "bone_prior_applied": prior if prior is None or isinstance(prior, str)
                     else "given proportions",
                     "depth_order_applied": uses_depth_order(
                         dictionary, method, opts.get("depth_order", base.depth_order)),
                     "flip_average_applied": uses_flip_average(
                         dictionary, method, opts.get("flip_average", base.flip_average)),
                     "mpjpe_scale": "prediction * Z_root / f (true root depth); 1 for cmu"},
        "lift_time_s": t_lift,
    })
    out["wall_time_s"] = time.perf_counter() - t0
    if return_per_frame:
        out["per_frame"] = {**frame, "actions": ps.actions, "keys": ps.keys, "views": ps.views,
                            "pred": pred, "gt": gt}
    return out


def format_table(result: dict) -> str:
    """The per-action table (mm) that ``sdm eval`` prints."""
    rows = [f"{'action':<16}{'frames':>8}{'PA-MPJPE':>10}{'N-MPJPE':>10}{'MPJPE':>10}"]
    for act, r in result["per_action"].items():
        rows.append(f"{act:<16}{r['frames']:>8}{r['pa_mpjpe_mm']:>10.1f}{r['n_mpjpe_mm']:>10.1f}"
                    f"{r['mpjpe_mm']:>10.1f}")
    a = result["action_average"]
    rows.append(f"{'Average':<16}{'':>8}{a['pa_mpjpe_mm']:>10.1f}{a['n_mpjpe_mm']:>10.1f}"
                f"{a['mpjpe_mm']:>10.1f}")
    rows.append(f"{'All frames':<16}{result['frames']:>8}{result['pa_mpjpe_mm']:>10.1f}"
                f"{result['n_mpjpe_mm']:>10.1f}{result['mpjpe_mm']:>10.1f}")
    return "\n".join(rows)


__all__ = [
    "PROTOCOLS",
    "ProtocolSet",
    "build_cmu",
    "build_h36m",
    "build_humaneva",
    "build_protocol",
    "evaluate",
    "format_table",
]
