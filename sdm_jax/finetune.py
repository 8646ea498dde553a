"""Fine-tune an SDM dictionary through the solver on a protocol's training frames.

The paper learns its dictionaries from 3D poses alone (:mod:`sdm_jax.learn`); nothing in that
objective rewards what lifting 2D needs. :func:`finetune` continues from such a dictionary with
Adam on the PA-MPJPE of the lifted training frames, differentiated through the solver by implicit
differentiation (:func:`sdm_jax.nn.fit`): 2D/3D pairs come from the training subjects' 3D poses
seen by random virtual cameras (``cameras="virtual"``, the default: 3D mocap alone) or projected
with the protocol's own cameras (``"dataset"``; :mod:`sdm_jax.protocols`), every frame starts
from its true camera (a training-time choice: the gradient is that of the solution in the right
basin), a validation split of whole sequences picks the checkpoint, and the test subjects are
refused.

    from sdm_jax import Dictionary
    from sdm_jax.finetune import finetune

    d = Dictionary.load("h36m_sdm.npz")
    d_ft, report = finetune(d, "positions_3d_10hz.npz", protocol="h36m")   # cameras.h5 beside it
    d_ft.save("h36m_sdm_ft.npz")            # records alpha/beta: `sdm eval` needs no flags

The defaults are :data:`sdm_jax.recipes.FINETUNE_RECIPES` (1,500 steps of 32 frames, cosine decay
from 1e-3, 25,000 frames). :func:`training_frames` and :data:`TEST_SUBJECTS` are shared with
``sdm tune``, which takes its validation frames from training subjects the same way.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from sdm_jax import depth
from sdm_jax._checks import positive_int
from sdm_jax.camera import camera_angle_deg, kabsch_cameras
from sdm_jax.dictionary import Dictionary, resolve_hyperparameters
from sdm_jax.lift import depth_logits, learned_cameras, mean_shape
from sdm_jax.protocols import PROTOCOLS, ProtocolSet, build_protocol, build_virtual
from sdm_jax.recipes import FINETUNE_RECIPES
from sdm_jax.skeletons import convert
from sdm_jax.start import FIT_DEFAULTS as START_FIT_DEFAULTS
from sdm_jax.start import fit as fit_network

#: Each protocol's test subjects (CMU: its test split), refused for training and validation
#: unless ``allow_test_subjects=True``.
TEST_SUBJECTS = {"h36m": ("S9", "S11"),
                 "humaneva": ("Validate/S1", "Validate/S2", "Validate/S3"),
                 "cmu": ("test",)}
SCHEDULES = ("constant", "cosine")
#: Where training 2D comes from: random virtual cameras (3D mocap alone, the paper's setting) or
#: the dataset's own cameras (Human3.6M's calibration: paired 2D-3D supervision).
CAMERA_MODES = ("virtual", "dataset")
#: build_virtual options ``build_options`` may hold in virtual mode.
_VIRTUAL_OPTIONS = ("actions", "stride", "allow_pickle", "views_per_pose", "elevation_deg",
                    "roll_deg", "noise_std", "jitter_definitions", "distance_m",
                    "off_axis_deg", "mirror")
STARTS = ("true", "identity")
#: Virtual views of each training pose for :func:`fit_start`.
START_VIEWS = 4
RECIPE_KEYS = ("train_subjects", "train_frames", "steps", "batch_size", "learning_rate",
               "schedule", "seed", "cameras", "distance_m", "mirror")
_NAMES = {"h36m": "Human3.6M", "humaneva": "HumanEva-I", "cmu": "CMU"}


def finetune_recipe(protocol: str) -> dict:
    """A copy of ``FINETUNE_RECIPES[protocol]``; ``ValueError`` for an unknown protocol."""
    if protocol not in FINETUNE_RECIPES:
        raise ValueError(f"unknown protocol {protocol!r}; choose one of {PROTOCOLS}")
    r = dict(FINETUNE_RECIPES[protocol])
    r["train_subjects"] = list(r["train_subjects"])
    return r


# -- frames -------------------------------------------------------------------------------------
def subject_of(protocol: str, key: str) -> str:
    """The subject (CMU: split) of a :class:`~sdm_jax.protocols.ProtocolSet` sequence key:
    ``"S1/Directions"`` -> ``"S1"``, ``"Train/S1/Jog 1 chunk0"`` -> ``"Train/S1"``,
    ``"train/walking/walking_1"`` -> ``"train"``."""
    parts = str(key).split("/")
    return "/".join(parts[:2]) if protocol == "humaneva" else parts[0]


def check_subjects(protocol: str, subjects, what: str, allow_test_subjects: bool = False) -> list:
    """``subjects`` as a list of str; ``ValueError`` when empty or (unless allowed) holding one
    of the protocol's :data:`TEST_SUBJECTS`."""
    if isinstance(subjects, str):
        subjects = [subjects]
    subjects = [str(s) for s in subjects]
    if not subjects:
        raise ValueError(f"{what}: no subjects given")
    test = sorted(set(subjects) & set(TEST_SUBJECTS[protocol]))
    if test and not allow_test_subjects:
        name = "split" if protocol == "cmu" else "subjects"
        raise ValueError(
            f"{' and '.join(TEST_SUBJECTS[protocol])} {'is' if protocol == 'cmu' else 'are'} the "
            f"{_NAMES[protocol]} test {name} (the test subjects of the protocol): not for "
            f"{what}; got {test} (pass allow_test_subjects=True, --allow-test-subjects, to use "
            "them anyway)")
    return subjects


def _concat(sets: list[ProtocolSet]) -> ProtocolSet:
    if len(sets) == 1:
        return sets[0]
    a = sets[0]
    cat = lambda name: np.concatenate([getattr(s, name) for s in sets])
    return ProtocolSet(a.name, a.skeleton, cat("x2d"), cat("gt3d"), cat("mm_per_unit"),
                       cat("actions"), cat("keys"), cat("views"),
                       {**a.settings, "parts": [s.settings for s in sets]})


def evenly(ps: ProtocolSet, n: int | None) -> ProtocolSet:
    """At most ``n`` frames of ``ps``, evenly spaced (as the protocol builders' ``max_frames``)."""
    if n is None or n >= ps.num_frames:
        return ps
    return ps.take(np.unique(np.linspace(0, ps.num_frames - 1, int(n)).round().astype(int)))


def camera_mode(protocol: str, cameras) -> tuple[str, object]:
    """``(mode, cameras.h5 or None)`` of a ``cameras`` argument: ``"virtual"``, ``"dataset"``,
    ``None`` (dataset) or a Human3.6M ``cameras.h5`` path (dataset, that file)."""
    if cameras is None or (isinstance(cameras, str) and cameras == "dataset"):
        return "dataset", None
    if isinstance(cameras, str) and cameras == "virtual":
        return "virtual", None
    if protocol != "h36m":
        raise ValueError(f"cameras must be one of {CAMERA_MODES} for {protocol} (a cameras.h5 "
                         f"file applies to h36m only), got {cameras!r}")
    return "dataset", cameras


def training_frames(protocol: str, data, subjects, *, cameras=None, max_frames: int | None = None,
                    build_options: dict | None = None, allow_test_subjects: bool = False,
                    seed: int = 0) -> ProtocolSet:
    """2D/3D frames of some subjects of a protocol (every camera), refusing its test subjects.

    Args:
      protocol: ``"h36m"``, ``"humaneva"`` or ``"cmu"``.
      data: the protocol's 3D file (``positions_3d_10hz.npz``, ``data_3d_humaneva15.npz``, CMU
        ``positions_3d.npz``), or a :class:`~sdm_jax.protocols.ProtocolSet` to select from.
      subjects: H3.6M / HumanEva subjects (``"S8"``, ``"Train/S1"``), CMU splits (``"train"``).
      cameras: ``"virtual"`` (the 3D seen by random cameras,
        :func:`~sdm_jax.protocols.build_virtual`, seeded by ``seed``; no calibration used),
        ``"dataset"`` or ``None`` (the protocol's own 2D), or a Human3.6M ``cameras.h5``
        (dataset; default the one next to ``data``).
      max_frames: then at most this many frames, evenly spaced.
      build_options: more keyword arguments of :func:`sdm_jax.protocols.build_protocol`
        (``views``, ``actions``, ``data2d``, ``camera``, ``allow_pickle``, ``stride``, ...) or,
        in virtual mode, of :func:`~sdm_jax.protocols.build_virtual` (``views_per_pose``,
        ``elevation_deg``, ``roll_deg``, ``noise_std``, ``jitter_definitions``, ``actions``,
        ``stride``, ``allow_pickle``).
      seed: the virtual cameras' seed.
    Returns:
      :class:`~sdm_jax.protocols.ProtocolSet`: ``x2d (F, 2, P)`` (pixels; mm for CMU),
      ``gt3d (F, 3, P)`` camera-frame mm, root-centred, and per-frame sequence keys.
    """
    if protocol not in PROTOCOLS:
        raise ValueError(f"unknown protocol {protocol!r}; choose one of {PROTOCOLS}")
    subjects = check_subjects(protocol, subjects, "these frames", allow_test_subjects)
    mode, h5 = camera_mode(protocol, cameras)
    if mode == "virtual":
        if isinstance(data, ProtocolSet):
            raise ValueError("virtual cameras need the 3D file, not a ProtocolSet (whose 2D is "
                             "already made)")
        opts = dict(build_options or {})
        bad = sorted(set(opts) - set(_VIRTUAL_OPTIONS))
        if bad:
            raise ValueError(f"{bad} do not apply to virtual cameras (options: "
                             f"{list(_VIRTUAL_OPTIONS)})")
        if protocol == "cmu":
            opts.pop("allow_pickle", None)
        return evenly(build_virtual(protocol, data, subjects=subjects, seed=int(seed), **opts),
                      max_frames)
    cameras = h5
    if isinstance(data, ProtocolSet):
        if data.name != protocol:
            raise ValueError(f"data is a {data.name!r} ProtocolSet, not {protocol!r}")
        have = np.array([subject_of(protocol, k) for k in data.keys])
        missing = sorted(set(subjects) - set(have))
        if missing:
            raise ValueError(f"the given frames hold no {missing} (they have "
                             f"{sorted(set(have))})")
        ps = data.take(np.flatnonzero(np.isin(have, subjects)))
    else:
        opts = dict(build_options or {})
        if protocol == "h36m":
            opts["cameras"] = cameras
        elif cameras is not None:
            raise ValueError(f"cameras applies to h36m only; {protocol} makes its own views")
        try:
            if protocol == "cmu":
                ps = _concat([build_protocol("cmu", data, split=s, **opts) for s in subjects])
            else:
                ps = build_protocol(protocol, data, subjects=tuple(subjects)
                                    if protocol == "humaneva" else list(subjects), **opts)
        except TypeError as exc:   # an unknown build option
            raise ValueError(f"bad build option for {protocol}: {exc}") from None
    return evenly(ps, max_frames)


def true_cameras(gt3d, dictionary: Dictionary) -> np.ndarray:
    """``(F, 2, 3)`` float64: each frame's true camera relative to the dictionary's frame.

    Kabsch rotation of the dictionary's mean training shape (``metadata["normalisation"]
    ["mean_shape"]``, ``(3, P)``) onto the camera-frame ground truth ``gt3d`` ``(F, 3, P)``: a
    start no test-time method has, used for training (and diagnostics) only.
    """
    try:
        mean = np.asarray(dictionary.metadata["normalisation"]["mean_shape"], np.float64)
    except (KeyError, TypeError):
        raise ValueError("the dictionary records no normalisation.mean_shape, so its frame is "
                         "unknown: use start='identity' (--start identity)") from None
    if mean.shape != np.shape(gt3d)[1:]:
        raise ValueError(f"the dictionary's mean shape is {mean.shape}, the poses "
                         f"{np.shape(gt3d)[1:]}")
    return kabsch_cameras(gt3d, mean)


def to_dictionary_skeleton(ps: ProtocolSet, dictionary: Dictionary):
    """``(x2d (F, 2, P), gt3d (F, 3, P))`` of ``ps`` in the dictionary's joint set."""
    sk = dictionary.skeleton
    if sk in (ps.skeleton, "unknown"):
        if dictionary.num_joints != ps.x2d.shape[2]:
            raise ValueError(f"the dictionary has {dictionary.num_joints} joints, the "
                             f"{ps.name} frames {ps.x2d.shape[2]} ({ps.skeleton})")
        return ps.x2d, ps.gt3d
    try:
        return convert(ps.x2d, ps.skeleton, sk), convert(ps.gt3d, ps.skeleton, sk)
    except ValueError as exc:
        raise ValueError(f"the dictionary's skeleton {sk!r} does not fit the {ps.name} frames "
                         f"({ps.skeleton}): {exc}") from None


# -- the report ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class FinetuneReport:
    """What :func:`finetune` did (:meth:`to_dict` is JSON-ready).

    Attributes:
      protocol: ``"h36m"``, ``"humaneva"`` or ``"cmu"``.
      train_subjects: subjects (CMU: splits) the training frames came from.
      train_frames, val_frames: frame counts (every camera view is a frame).
      validation: how the validation frames were chosen, in words (``"none"`` without them).
      validation_sequences: sequence keys held out for validation (``[]`` without them).
      settings: the recipe used (``steps``, ``batch_size``, ``learning_rate``, ``schedule``,
        ``seed``, ``train_frames`` asked for) and ``train_hyper``, ``start``, ``eval_every``.
      alpha, beta: the solver weights the output dictionary records (the start's unless
        ``train_hyper``); alpha0, beta0: those fine-tuning started from.
      losses: ``(steps,)`` training PA-MPJPE (mm) of every minibatch.
      checkpoints: ``[(step, validation PA-MPJPE mm), ...]``, step 0 = the start dictionary.
      best_step: the step whose atoms the output holds (the argmin of ``checkpoints``;
        ``steps`` without validation).
      wall_s: seconds for the whole call (frames, compilation, fitting, checkpoints).
    """

    protocol: str
    train_subjects: list
    train_frames: int
    val_frames: int
    validation: str
    validation_sequences: list
    settings: dict
    alpha: float
    beta: float
    alpha0: float
    beta0: float
    losses: list = field(repr=False)
    checkpoints: list
    best_step: int
    wall_s: float

    @property
    def validation_start(self) -> float | None:
        """Validation PA-MPJPE (mm) of the starting dictionary (``None`` without validation)."""
        return self.checkpoints[0][1] if self.checkpoints else None

    @property
    def validation_best(self) -> float | None:
        """Validation PA-MPJPE (mm) of the kept checkpoint (``None`` without validation)."""
        return min(v for _, v in self.checkpoints) if self.checkpoints else None

    def to_dict(self) -> dict:
        out = asdict(self)
        out["checkpoints"] = [[int(k), float(v)] for k, v in self.checkpoints]
        out["validation_start_mm"] = self.validation_start
        out["validation_best_mm"] = self.validation_best
        return out


def _validation_split(protocol, pool: ProtocolSet, validation, seed):
    """``(train, val or None, description, held-out keys)`` for a fraction of whole sequences."""
    frac = float(validation)
    if not 0.0 < frac < 1.0:
        raise ValueError(f"a validation fraction must lie in (0, 1), got {frac}")
    keys = list(dict.fromkeys(pool.keys))
    if len(keys) < 2:
        raise ValueError(f"a validation fraction needs at least 2 sequences, the training "
                         f"frames have {len(keys)}; give validation subjects or None")
    n_val = min(len(keys) - 1, max(1, round(frac * len(keys))))
    rng = np.random.default_rng(seed)
    held = sorted(keys[i] for i in rng.choice(len(keys), size=n_val, replace=False))
    is_val = np.isin(pool.keys, held)
    desc = (f"{n_val} of the {len(keys)} training sequences ({frac:g}, whole sequences, every "
            f"view, seed {seed}), held out of training")
    return pool.take(np.flatnonzero(~is_val)), pool.take(np.flatnonzero(is_val)), desc, held


# -- fine-tuning --------------------------------------------------------------------------------
def finetune(dictionary: Dictionary, data, *, protocol: str | None = None, cameras=None,
             subjects: Sequence[str] | None = None,
             validation: float | str | Sequence[str] | ProtocolSet | None = 0.1,
             val_frames: int = 100, eval_every: int = 100, train_frames: int | None = None,
             steps: int | None = None, batch_size: int | None = None,
             learning_rate: float | None = None, schedule: str | None = None,
             seed: int | None = None, alpha: float | None = None, beta: float | None = None,
             train_hyper: bool = False, start: str = "true", allow_test_subjects: bool = False,
             build_options: dict | None = None, mesh=None,
             progress: bool = True) -> tuple[Dictionary, FinetuneReport]:
    """Fine-tune an SDM dictionary through the solver on a protocol's training subjects.

    Args:
      dictionary: the SDM :class:`~sdm_jax.dictionary.Dictionary` to start from (``Bu (K, 3, P)``,
        ``Bv (Kv, 3, P)``; its dtype is the computation's). A skeleton other than the
        protocol's is converted to when the joints correspond.
      data: the protocol's 3D file (``positions_3d_10hz.npz``; ``data_3d_humaneva15.npz`` with
        ``build_options={"allow_pickle": True}``; CMU ``positions_3d.npz``), or a
        :class:`~sdm_jax.protocols.ProtocolSet` of 2D/3D training frames (then ``protocol`` is
        its ``name``).
      protocol: ``"h36m"``, ``"humaneva"`` or ``"cmu"`` (required with a file).
      cameras: where the training 2D comes from: ``"virtual"`` (every training pose seen by
        ``views_per_pose`` random orthographic cameras, :func:`~sdm_jax.protocols.build_virtual`,
        drawn with ``seed``: 3D mocap alone, no calibration), ``"dataset"`` (the protocol's own
        2D: Human3.6M's four calibrated cameras, HumanEva's C1, CMU's orbit), or a Human3.6M
        ``cameras.h5`` (dataset, that file; default the one next to ``data``). Default: the
        recipe's (:data:`~sdm_jax.recipes.FINETUNE_RECIPES`). Validation frames come the same
        way.
      subjects: training subjects (CMU: splits); default those of a ProtocolSet, else the
        recipe's (H3.6M S1 S5 S6 S7 S8, HumanEva Train/S1-S3, CMU train). The test subjects
        (:data:`TEST_SUBJECTS`: S9, S11; Validate/S1-S3; test) are refused unless
        ``allow_test_subjects``.
      validation: the frames that pick the checkpoint: a fraction in (0, 1) of the training
        sequences (whole sequences, every view, drawn with ``seed``; default 0.1), held out of
        training; subject names (held out of the default training subjects; an explicit
        ``subjects`` must not contain them); a ``ProtocolSet`` used as given; or ``None`` (no
        validation: the last iterate is kept).
      val_frames: at most this many validation frames, evenly spaced (not for a ProtocolSet).
      eval_every: steps between checkpoint evaluations (also before the first and after the
        last step).
      train_frames, steps, batch_size, learning_rate, schedule, seed: the recipe
        (:data:`sdm_jax.recipes.FINETUNE_RECIPES`) where ``None``. ``schedule``: ``"cosine"``
        (decay from ``learning_rate`` to 0 over ``steps``) or ``"constant"``.
      alpha, beta: solver weights (> 0); default the dictionary's recorded ones
        (:attr:`Dictionary.hyperparameters`).
      train_hyper: also learn alpha and beta (default: fixed).
      start: ``"true"`` (every frame starts from its true camera, :func:`true_cameras`; needs
        the dictionary's recorded mean shape) or ``"identity"``.
      build_options: more keyword arguments of :func:`sdm_jax.protocols.build_protocol` (or,
        with virtual cameras, of :func:`~sdm_jax.protocols.build_virtual`: ``distance_m``
        defaults to the recipe's, ``None`` for orthographic views).
      mesh: data parallelism over a :class:`jax.sharding.Mesh` (or ``"all"``), as in
        :func:`sdm_jax.nn.fit`.
      progress: tqdm bar over the steps.
    Returns:
      ``(Dictionary, FinetuneReport)``: the fine-tuned atoms (same shapes and dtype) with the
      start's metadata plus ``fine_tuned`` (the settings) and ``solver`` (alpha, beta, source:
      :meth:`Dictionary.with_hyperparameters`).
    Raises:
      ValueError: test subjects, overlapping train/validation subjects, bad settings or data.
    """
    from sdm_jax import nn

    t0 = time.perf_counter()
    if not isinstance(dictionary, Dictionary) or dictionary.Bv is None:
        raise ValueError("finetune needs an SDM Dictionary (with Bv)")
    if isinstance(data, ProtocolSet):
        if protocol not in (None, data.name):
            raise ValueError(f"data is a {data.name!r} ProtocolSet, not protocol={protocol!r}")
        protocol = data.name
    elif protocol is None:
        raise ValueError(f"protocol is required with a data file; one of {PROTOCOLS}")
    rec = finetune_recipe(protocol)
    given = {"train_frames": train_frames, "steps": steps, "batch_size": batch_size,
             "learning_rate": learning_rate, "schedule": schedule, "seed": seed,
             "cameras": None if cameras is None else (
                 cameras if isinstance(cameras, str) and cameras in CAMERA_MODES else "dataset")}
    rec.update({k: v for k, v in given.items() if v is not None})
    for k in ("train_frames", "steps", "batch_size"):
        positive_int(rec[k], k)
    positive_int(val_frames, "val_frames")
    positive_int(eval_every, "eval_every")
    if isinstance(rec["seed"], bool) or int(rec["seed"]) != rec["seed"]:
        raise ValueError(f"seed must be an integer, got {rec['seed']!r}")
    if not (np.isfinite(rec["learning_rate"]) and rec["learning_rate"] > 0):
        raise ValueError(f"learning_rate must be > 0, got {rec['learning_rate']}")
    if rec["schedule"] not in SCHEDULES:
        raise ValueError(f"schedule must be one of {SCHEDULES}, got {rec['schedule']!r}")
    if start not in STARTS:
        raise ValueError(f"start must be one of {STARTS}, got {start!r}")
    alpha0, beta0 = resolve_hyperparameters(dictionary, alpha, beta)
    if not (alpha0 > 0 and beta0 > 0):
        raise ValueError(f"fine-tuning needs alpha > 0 and beta > 0 (the solver's implicit "
                         f"gradient is singular at 0), got alpha={alpha0}, beta={beta0}")

    val_subjects = None
    if isinstance(validation, bool):
        raise ValueError("validation must be a fraction, subject names, a ProtocolSet or None, "  # noqa: TRY004 - a bad value of an accepted argument, like the others
                         f"not {validation!r}")
    if validation is None or isinstance(validation, ProtocolSet | int | float | np.floating):
        pass
    else:
        val_subjects = check_subjects(protocol, validation, "validation", allow_test_subjects)
    if subjects is None:
        # a ProtocolSet's own subjects, else the recipe's; validation subjects held out of them
        pool = (sorted({subject_of(protocol, k) for k in data.keys})
                if isinstance(data, ProtocolSet) else rec["train_subjects"])
        train_subjects = [s for s in pool if s not in (val_subjects or [])]
    else:
        train_subjects = list(subjects) if not isinstance(subjects, str) else [subjects]
        clash = sorted(set(train_subjects) & set(val_subjects or []))
        if clash:
            raise ValueError(f"{clash} cannot be both training and validation subjects")
    train_subjects = check_subjects(protocol, train_subjects, "fine-tuning", allow_test_subjects)
    rec["train_subjects"] = train_subjects
    if isinstance(validation, ProtocolSet):
        if validation.name != protocol:
            raise ValueError(f"validation frames are {validation.name!r}, not {protocol!r}")
        vs = sorted({subject_of(protocol, k) for k in validation.keys})
        check_subjects(protocol, vs, "validation", allow_test_subjects)

    if isinstance(data, ProtocolSet) and cameras is None:
        rec["cameras"] = "dataset"          # its 2D is made already
    if rec["cameras"] == "virtual" and isinstance(data, ProtocolSet):
        raise ValueError("cameras='virtual' needs the 3D file, not a ProtocolSet; pass "
                         "cameras='dataset' to train on the ProtocolSet's 2D")
    mode, h5 = camera_mode(protocol, cameras if cameras is not None else rec["cameras"])
    if mode == "virtual":
        # the recipe's camera distance and mirroring unless build_options name them
        build_options = {"distance_m": rec["distance_m"], "mirror": rec["mirror"],
                         **(build_options or {})}
        d = build_options["distance_m"]
        rec["distance_m"] = None if d is None else [float(v) for v in d]
        rec["mirror"] = bool(build_options["mirror"])
    else:
        rec["distance_m"], rec["mirror"] = None, False
    kw = {"cameras": mode if h5 is None else h5, "build_options": build_options,
          "allow_test_subjects": allow_test_subjects, "seed": int(rec["seed"])}
    held = []
    if validation is None:
        train, val, desc = training_frames(protocol, data, train_subjects, **kw), None, "none"
    elif isinstance(validation, ProtocolSet):
        train, val = training_frames(protocol, data, train_subjects, **kw), validation
        shared = sorted(set(val.keys) & set(train.keys))
        if shared:
            raise ValueError(f"the validation frames share {len(shared)} sequence(s) with the "
                             f"training frames (first {shared[0]!r})")
        desc = f"{validation.num_frames} given frames of {' '.join(vs)}"
    elif val_subjects is not None:
        train = training_frames(protocol, data, train_subjects, **kw)
        val = training_frames(protocol, data, val_subjects, max_frames=val_frames,
                              **{**kw, "seed": kw["seed"] + 1})
        desc = f"held-out subjects {' '.join(val_subjects)}, {val.num_frames} evenly spaced frames"
    else:
        pool = training_frames(protocol, data, train_subjects, **kw)
        train, val, desc, held = _validation_split(protocol, pool, validation, rec["seed"])
        val = evenly(val, val_frames)
        desc += f", {val.num_frames} evenly spaced frames"
    train = evenly(train, rec["train_frames"])

    dt = np.dtype(dictionary.Bu.dtype)
    X, G = (a.astype(dt) for a in to_dictionary_skeleton(train, dictionary))
    R0 = true_cameras(G, dictionary).astype(dt) if start == "true" else None
    vtuple = None
    if val is not None:
        vx, vg = (a.astype(dt) for a in to_dictionary_skeleton(val, dictionary))
        vtuple = (vx, vg) if start != "true" else (vx, vg, true_cameras(vg, dictionary).astype(dt))

    import optax

    lr = (optax.cosine_decay_schedule(rec["learning_rate"], rec["steps"])
          if rec["schedule"] == "cosine" else rec["learning_rate"])
    # start='identity' means [I | 0] everywhere, not the layer's mean-shape cameras
    layer = nn.SDMLayer.from_dictionary(dictionary, alpha0, beta0,
                                        init="identity" if start == "identity" else "auto")
    res = nn.fit(layer, X, G, steps=rec["steps"], learning_rate=lr, batch_size=rec["batch_size"],
                 train_hyper=train_hyper, R0=R0, progress=progress, seed=rec["seed"],
                 validation=vtuple, eval_every=eval_every, mesh=mesh)
    alpha_ft, beta_ft = ((float(res.layer.alpha), float(res.layer.beta)) if train_hyper
                         else (float(alpha0), float(beta0)))
    settings = {**{k: rec[k] for k in RECIPE_KEYS if k != "train_subjects"},
                "train_hyper": bool(train_hyper), "start": start, "eval_every": int(eval_every)}
    record = {**{k: rec[k] for k in RECIPE_KEYS}, "train_frames": train.num_frames,
              "protocol": protocol, "alpha": float(alpha0), "beta": float(beta0),
              "train_hyper": bool(train_hyper), "best_step": int(res.best_step),
              "validation": desc, "val_frames": 0 if val is None else val.num_frames,
              "loss": "PA-MPJPE (mm)",
              "start": "true camera (training only)" if start == "true" else "identity"}
    if isinstance(data, str | Path):
        record["data"] = Path(data).name
    if rec["cameras"] == "virtual":
        record["virtual_cameras"] = {k: train.settings[k] for k in
                                     ("views_per_pose", "elevation_deg", "roll_deg",
                                      "noise_std_mm", "seed", "jitter_definitions",
                                      "camera", "distance_m", "off_axis_deg", "mirror")}
    tuned = res.layer.to_dictionary(skeleton=dictionary.skeleton,
                                    metadata={**dictionary.metadata, "fine_tuned": record})
    # the start network predicts cameras in the atoms' frame, which fine-tuning keeps
    tuned = tuned.with_camera_start(dictionary.camera_start,
                                    dictionary.metadata.get("camera_start"))
    # the depth-order network reads only the 2D, so it stays valid for any atoms
    tuned = tuned.with_depth_order(dictionary.depth_order, dictionary.metadata.get("depth_order"))
    how = "learned" if train_hyper else "kept"
    tuned = tuned.with_hyperparameters(
        alpha_ft, beta_ft,
        source=(f"sdm finetune: {protocol}, {rec['steps']} steps on {train.num_frames} frames of "
                f"{' '.join(train_subjects)}; alpha/beta {how}"))
    report = FinetuneReport(
        protocol=protocol, train_subjects=train_subjects, train_frames=train.num_frames,
        val_frames=0 if val is None else val.num_frames, validation=desc,
        validation_sequences=[str(k) for k in held], settings=settings, alpha=alpha_ft,
        beta=beta_ft, alpha0=float(alpha0), beta0=float(beta0),
        losses=[float(v) for v in res.losses],
        checkpoints=[(int(k), float(v)) for k, v in res.validation],
        best_step=int(res.best_step), wall_s=time.perf_counter() - t0)
    return tuned, report


# -- the learned start camera -------------------------------------------------------------------
def fit_start(dictionary: Dictionary, data, *, protocol: str, subjects=None,
              views_per_pose: int = START_VIEWS, distance_m="recipe", mirror="recipe",
              max_frames: int | None = None, allow_pickle: bool = False,
              allow_test_subjects: bool = False, progress: bool = False,
              depth_order: bool = True, **fit_options) -> tuple[Dictionary, dict]:
    """Train a start camera network (:mod:`sdm_jax.start`) for ``dictionary`` from 3D alone,
    and with it a depth-order network (:mod:`sdm_jax.depth`) on the same views.

    Training 2D: the training subjects' 3D poses seen by random virtual cameras
    (:func:`training_frames` with ``cameras="virtual"``, ``views_per_pose`` views each, seeded by
    the fit's ``seed``), converted to the dictionary's joints; no dataset calibration is used.

    Args:
      dictionary: the :class:`Dictionary` the cameras are for; it must record its mean training
        shape (``metadata["normalisation"]["mean_shape"]``), which defines its frame.
      data: the protocol's 3D file; protocol: ``"h36m"``, ``"humaneva"`` or ``"cmu"``.
      subjects: training subjects (CMU: splits); default the protocol's training subjects
        (:data:`~sdm_jax.recipes.FINETUNE_RECIPES`); the test subjects are refused unless
        ``allow_test_subjects``.
      distance_m: ``"recipe"`` (the protocol's :data:`~sdm_jax.recipes.VIRTUAL_DISTANCE_M`),
        ``None`` (orthographic) or ``(low, high)`` metres (pinhole cameras).
      mirror: ``"recipe"`` (the protocol's :data:`~sdm_jax.recipes.FINETUNE_RECIPES`), or
        whether each view shows its pose's mirror image with probability 1/2
        (:func:`~sdm_jax.protocols.build_virtual`).
      max_frames: at most this many training views, evenly spaced.
      depth_order: also train the depth-order network on the same views
        (:data:`sdm_jax.depth.FIT_DEFAULTS`, with ``fit_options`` but ``hidden`` applied);
        ``False`` keeps the dictionary's (if any).
      fit_options: :func:`sdm_jax.start.fit`'s settings (``steps``, ``hidden``, ``seed``, ...).
    Returns:
      ``(dictionary with camera_start, info)``; ``info`` (also in the output's
      ``metadata["camera_start"]``) records the data and settings, and the network's median
      camera error on up to 2,000 of the training views (``training_camera_error_deg``,
      degrees); with ``depth_order``, ``info["depth_order"]`` (also
      ``metadata["depth_order"]``) records that network's fit and its sign accuracy on those
      views (``training_sign_accuracy``).
    """
    rec = finetune_recipe(protocol)
    subjects = rec["train_subjects"] if subjects is None else subjects
    if mean_shape(dictionary) is None:
        raise ValueError("the dictionary records no normalisation.mean_shape, so the frame its "
                         "cameras live in is unknown; a start network cannot be trained for it")
    if isinstance(distance_m, str):
        if distance_m != "recipe":
            raise ValueError(f"distance_m must be 'recipe', None or (low, high), got "
                             f"{distance_m!r}")
        distance_m = rec["distance_m"]
    if isinstance(mirror, str):
        if mirror != "recipe":
            raise ValueError(f"mirror must be 'recipe', True or False, got {mirror!r}")
        mirror = rec["mirror"]
    opts = {**START_FIT_DEFAULTS, **fit_options}
    build = {"views_per_pose": int(views_per_pose), "distance_m": distance_m,
             "allow_pickle": bool(allow_pickle), "mirror": bool(mirror)}
    train = training_frames(protocol, data, subjects, cameras="virtual", max_frames=max_frames,
                            build_options=build, allow_test_subjects=allow_test_subjects,
                            seed=int(opts["seed"]))
    x2d, gt3d = to_dictionary_skeleton(train, dictionary)
    res = fit_network(x2d, gt3d, mean_shape(dictionary), progress=progress, **opts)
    # how far the predicted cameras are from the targets on (some of) the training views: a
    # check a user can read, not a validation (docs/accuracy-gap.md 2b compares the starts)
    pick = np.unique(np.linspace(0, len(x2d) - 1, min(len(x2d), 2000)).round().astype(int))
    R = learned_cameras(x2d[pick], np.ones((pick.size, x2d.shape[2])), res.layers)
    err = float(np.median(camera_angle_deg(R, kabsch_cameras(gt3d[pick], mean_shape(dictionary)))))
    info = {"protocol": protocol, "subjects": [str(s) for s in subjects],
            "views": int(train.num_frames), "views_per_pose": int(views_per_pose),
            "distance_m": None if distance_m is None else [float(v) for v in distance_m],
            "mirror": bool(mirror),
            "elevation_deg": list(train.settings.get("elevation_deg", ())),
            "roll_deg": list(train.settings.get("roll_deg", ())),
            "fit": {k: (list(v) if isinstance(v, tuple) else v) for k, v in opts.items()},
            "final_loss": float(res.history[-1]), "wall_s": round(res.wall_s, 1),
            "training_camera_error_deg": round(err, 2),
            "made_by": "sdm learn-start"}
    out = dictionary.with_camera_start(res.layers, info)
    if not depth_order:
        return out, info
    # the same steps, batches, step size, dropout and seed as the start network; its own widths
    dopts = {**depth.FIT_DEFAULTS, **{k: v for k, v in fit_options.items() if k != "hidden"},
             "seed": int(opts["seed"])}
    dres = depth.fit(x2d, gt3d, dictionary.skeleton, progress=progress, **dopts)
    lg = depth_logits(x2d[pick], np.ones((pick.size, x2d.shape[2])), dres.layers)
    acc = float(np.mean((lg > 0) == (depth.depth_labels(gt3d[pick], dictionary.skeleton) > 0)))
    dinfo = {"views": int(train.num_frames), "subjects": info["subjects"],
             "distance_m": info["distance_m"],
             "fit": {k: (list(v) if isinstance(v, tuple) else v) for k, v in dopts.items()},
             "final_loss": float(dres.history[-1]), "wall_s": round(dres.wall_s, 1),
             "training_sign_accuracy": round(acc, 4), "made_by": "sdm learn-start"}
    info = {**info, "depth_order": dinfo}
    return out.with_depth_order(dres.layers, dinfo), info


__all__ = ["FINETUNE_RECIPES", "TEST_SUBJECTS", "FinetuneReport", "check_subjects", "evenly",
           "finetune", "finetune_recipe", "fit_start", "subject_of", "to_dictionary_skeleton",
           "training_frames", "true_cameras"]
