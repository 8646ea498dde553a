"""BVH motion files: parser, forward kinematics, and name-based mapping to our skeletons.

Conventions implemented (those of the BVH format as written by common exporters):

* Channels of a joint are applied in the order listed: ``CHANNELS 6 Xposition Yposition
  Zposition Zrotation Xrotation Yrotation`` gives the local transform ``T(x, y, z) Rz Rx Ry``
  (column vectors; angles in degrees), for any rotation order.
* A joint's local translation is its position channels when it has them (they replace the
  OFFSET, which is how the Bandai files and Blender's importer read them), else its OFFSET.
* ``End Site`` blocks become extra joints named ``<parent>_End`` (no channels).

Positions come out in the file's units and axes; :func:`to_skeleton` scales them and turns a
y-up file into our z-up convention with a proper rotation ``(x, y, z) -> (x, -z, y)``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sdm_jax.skeletons import get_skeleton

_ROT = ("Xrotation", "Yrotation", "Zrotation")
_POS = ("Xposition", "Yposition", "Zposition")


@dataclass(frozen=True)
class BVH:
    """A parsed BVH file.

    Attributes:
      joint_names: ``J`` names in file order (end sites as ``<parent>_End``).
      parents: ``J`` parent indices (``-1`` for the root).
      offsets: ``(J, 3)`` float64 OFFSETs in file units.
      channels: per joint, its channel names (empty for end sites).
      motion: ``(F, C)`` float64 channel values, ``C = sum(len(channels))``.
      frame_time: seconds per frame.
      source: file name (for messages).
    """

    joint_names: tuple[str, ...]
    parents: tuple[int, ...]
    offsets: np.ndarray
    channels: tuple[tuple[str, ...], ...]
    motion: np.ndarray
    frame_time: float
    source: str = "<bvh>"

    @property
    def num_frames(self) -> int:
        return int(self.motion.shape[0])

    @property
    def fps(self) -> float:
        return 1.0 / self.frame_time

    def positions(self) -> np.ndarray:
        """Forward kinematics: ``(F, J, 3)`` global joint positions in file units and axes."""
        return forward_kinematics(self)


def _axis_rotation(axis: str, deg: np.ndarray) -> np.ndarray:
    """``(F,)`` degrees -> ``(F, 3, 3)`` rotation about one axis (column-vector convention)."""
    a = np.deg2rad(deg)
    c, s = np.cos(a), np.sin(a)
    one, zero = np.ones_like(a), np.zeros_like(a)
    if axis == "X":
        m = [[one, zero, zero], [zero, c, -s], [zero, s, c]]
    elif axis == "Y":
        m = [[c, zero, s], [zero, one, zero], [-s, zero, c]]
    else:
        m = [[c, -s, zero], [s, c, zero], [zero, zero, one]]
    return np.moveaxis(np.array(m), (0, 1), (-2, -1))


def forward_kinematics(bvh: BVH) -> np.ndarray:
    """``(F, J, 3)`` global positions of all joints (see the module docstring for conventions)."""
    F, J = bvh.num_frames, len(bvh.joint_names)
    pos = np.zeros((F, J, 3))
    rot = np.zeros((F, J, 3, 3))
    col = 0
    for j in range(J):
        chans = bvh.channels[j]
        vals = bvh.motion[:, col:col + len(chans)]
        col += len(chans)
        local_t = np.broadcast_to(bvh.offsets[j], (F, 3)).copy()
        local_r = np.broadcast_to(np.eye(3), (F, 3, 3)).copy()
        for i, ch in enumerate(chans):
            if ch in _POS:
                local_t[:, _POS.index(ch)] = vals[:, i]
            else:  # rotations compose left to right in the listed order
                local_r = local_r @ _axis_rotation(ch[0], vals[:, i])
        p = bvh.parents[j]
        if p < 0:
            pos[:, j], rot[:, j] = local_t, local_r
        else:
            pos[:, j] = pos[:, p] + np.einsum("fij,fj->fi", rot[:, p], local_t)
            rot[:, j] = rot[:, p] @ local_r
    return pos


def _fail(src, lineno, msg):
    raise ValueError(f"{src}, line {lineno}: {msg}")


def parse_bvh(text: str, source: str = "<bvh>") -> BVH:
    """Parse BVH text. Malformed or truncated input raises ``ValueError`` naming the line."""
    lines = text.splitlines()
    names, parents, offsets, channels = [], [], [], []
    stack: list[int] = []
    pending = None          # joint index waiting for its "{"
    i = 0
    n = len(lines)
    while i < n and not lines[i].strip():
        i += 1
    if i >= n or lines[i].strip().upper() != "HIERARCHY":
        _fail(source, i + 1, "file does not start with HIERARCHY (not a BVH file?)")
    i += 1
    seen_root = False
    while i < n:
        raw = lines[i].strip()
        lineno = i + 1
        i += 1
        if not raw:
            continue
        tok = raw.split()
        head = tok[0].upper()
        if head in ("ROOT", "JOINT"):
            if head == "ROOT" and (seen_root or stack):
                _fail(source, lineno, "only one ROOT at the top level is supported")
            if head == "JOINT" and not stack:
                _fail(source, lineno, "JOINT outside any parent block")
            seen_root = True
            name = raw.split(None, 1)[1].strip() if len(tok) > 1 else ""
            if not name:
                _fail(source, lineno, f"{head} without a name")
            names.append(name)
            parents.append(stack[-1] if stack else -1)
            offsets.append(None)
            channels.append(())
            pending = len(names) - 1
        elif head == "END":
            if not stack:
                _fail(source, lineno, "End Site outside any joint")
            names.append(f"{names[stack[-1]]}_End")
            parents.append(stack[-1])
            offsets.append(None)
            channels.append(())
            pending = len(names) - 1
        elif head == "{":
            if pending is None:
                _fail(source, lineno, "unexpected '{'")
            stack.append(pending)
            pending = None
        elif head == "}":
            if not stack:
                _fail(source, lineno, "unbalanced '}'")
            j = stack.pop()
            if offsets[j] is None:
                _fail(source, lineno, f"joint {names[j]!r} has no OFFSET")
            if not stack:
                break
        elif head == "OFFSET":
            if not stack:
                _fail(source, lineno, "OFFSET outside a joint block")
            try:
                off = [float(v) for v in tok[1:]]
            except ValueError:
                _fail(source, lineno, f"OFFSET values are not numbers: {raw!r}")
            if len(off) != 3 or not np.all(np.isfinite(off)):
                _fail(source, lineno, f"OFFSET needs 3 finite numbers: {raw!r}")
            offsets[stack[-1]] = off
        elif head == "CHANNELS":
            if not stack:
                _fail(source, lineno, "CHANNELS outside a joint block")
            try:
                k = int(tok[1])
            except (IndexError, ValueError):
                _fail(source, lineno, f"CHANNELS needs a count: {raw!r}")
            chans = tuple(tok[2:])
            if len(chans) != k:
                _fail(source, lineno, f"CHANNELS declares {k} channels but lists {len(chans)}")
            bad = [c for c in chans if c not in _ROT + _POS]
            if bad:
                _fail(source, lineno, f"unknown channel(s) {bad}")
            channels[stack[-1]] = chans
        else:
            _fail(source, lineno, f"unexpected token {tok[0]!r} in HIERARCHY")
    else:
        _fail(source, n, "file ends inside HIERARCHY (truncated?)")
    if not names:
        _fail(source, 1, "no joints")
    # MOTION header
    while i < n and not lines[i].strip():
        i += 1
    if i >= n or lines[i].strip().upper() != "MOTION":
        _fail(source, i + 1, "expected MOTION after the hierarchy (truncated?)")
    i += 1

    def header(prefix):
        nonlocal i
        while i < n and not lines[i].strip():
            i += 1
        if i >= n:
            _fail(source, n, f"missing '{prefix}' line (truncated?)")
        m = re.match(rf"^\s*{prefix}\s*:?\s*(\S+)\s*$", lines[i], re.IGNORECASE)
        if not m:
            _fail(source, i + 1, f"expected '{prefix}: <value>', got {lines[i].strip()!r}")
        i += 1
        return m.group(1), i

    frames_txt, ln = header("Frames")
    try:
        n_frames = int(frames_txt)
    except ValueError:
        _fail(source, ln, f"Frames is not an integer: {frames_txt!r}")
    ft_txt, ln = header("Frame Time")
    try:
        frame_time = float(ft_txt)
    except ValueError:
        _fail(source, ln, f"Frame Time is not a number: {ft_txt!r}")
    if not frame_time > 0 or n_frames < 0:
        _fail(source, ln, "Frame Time must be > 0 and Frames >= 0")
    n_ch = sum(len(c) for c in channels)
    rows = []
    first_data_line = i + 1
    for k, line in enumerate(lines[i:]):
        s = line.strip()
        if not s:
            continue
        try:
            vals = np.array(s.split(), dtype=np.float64)
        except ValueError:
            _fail(source, first_data_line + k, "motion values are not numbers")
        if vals.size != n_ch:
            _fail(source, first_data_line + k, f"motion line has {vals.size} values, the "
                  f"hierarchy declares {n_ch} channels (truncated line?)")
        rows.append(vals)
    if len(rows) != n_frames:
        _fail(source, n, f"Frames says {n_frames} but {len(rows)} motion lines were found"
              + (" (truncated file?)" if len(rows) < n_frames else ""))
    motion = np.array(rows).reshape(n_frames, n_ch)
    if not np.all(np.isfinite(motion)):
        _fail(source, first_data_line, "motion contains NaN or inf")
    return BVH(joint_names=tuple(names), parents=tuple(parents),
               offsets=np.array(offsets, dtype=np.float64), channels=tuple(channels),
               motion=motion, frame_time=frame_time, source=source)


def load_bvh(path) -> BVH:
    """Read and parse a ``.bvh`` file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"BVH file not found: {path}")
    try:
        text = path.read_text(encoding="utf-8", errors="strict")
    except UnicodeDecodeError:
        text = path.read_text(encoding="latin-1")
    return parse_bvh(text, source=str(path))


# -- rig mapping -------------------------------------------------------------------------------
def _norm(name: str) -> str:
    """Lower-case, without a namespace prefix (``mixamorig:``) and without separators."""
    return re.sub(r"[^a-z0-9]", "", name.split(":")[-1].lower())


# Candidate base names per semantic key, most specific first. Sided keys get their side added
# as a prefix ("Left", "L") or suffix ("_L", "_Left") in every combination.
_CENTRE = {
    "pelvis": ("hips", "hip", "pelvis", "root"),
    "spine": ("chest", "spine1", "spine"),
    "neck_base": ("neck", "lowerneck", "neck1"),
    # H3.6M's "Neck/Nose" joint is where its Head bone starts: the base of the head.
    "nose": ("head", "upperneck"),
    "head": ("headtopend", "headend", "headtop", "headsite", "head"),
}
_SIDED = {
    "hip": ("upleg", "upperleg", "thigh", "femur", "hip"),
    "knee": ("leg", "lowerleg", "knee", "shin", "calf", "tibia"),
    "ankle": ("foot", "ankle"),
    "shoulder": ("arm", "upperarm", "humerus", "shoulder"),
    "elbow": ("forearm", "lowerarm", "elbow", "radius"),
    "wrist": ("hand", "wrist"),
}


def _candidates(key: str) -> tuple[str, ...]:
    if key in _CENTRE:
        return _CENTRE[key]
    side, base = key[0], key[1:]
    if side not in "lr" or base not in _SIDED:
        return ()
    word = "left" if side == "l" else "right"
    out = []
    for b in _SIDED[base]:
        out += [word + b, side + b, b + side, b + word]
    return tuple(out)


def rig_mapping(joint_names, dst) -> dict[int, int]:
    """Match BVH joint names to skeleton ``dst`` joints.

    Understands Bandai (``UpperLeg_L``), CMU BVH (``LeftUpLeg``, ``LHipJoint``), Mixamo
    (``mixamorig:LeftArm``) and ASF-like (``lfemur``) names.

    Returns:
      ``{dst joint index: BVH joint index}`` for every joint it could match.
    """
    d = get_skeleton(dst)
    norm = [_norm(n) for n in joint_names]
    out = {}
    for j, key in enumerate(d.keys):
        for cand in _candidates(key):
            if cand in norm:
                out[j] = norm.index(cand)
                break
    return out


def to_skeleton(bvh: BVH, dst, *, scale: float = 1.0, up: str = "y") -> np.ndarray:
    """Joint positions of a BVH in skeleton ``dst``, package layout.

    Args:
      bvh: a parsed file.  dst: ``"cmu15"`` or ``"h36m17"`` (any skeleton whose joints match).
      scale: multiply file units by this (Bandai files are in cm: 0.01 gives metres).
      up: ``"y"`` (most BVH files) rotates y-up to z-up; ``"z"`` keeps the axes.
    Returns:
      ``(F, 3, P)`` float64.
    """
    d = get_skeleton(dst)
    m = rig_mapping(bvh.joint_names, d)
    missing = [d.joint_names[j] for j in range(d.num_joints) if j not in m]
    if missing:
        raise ValueError(f"{bvh.source}: no BVH joint matches {d.name} joint(s) {missing}; "
                         f"BVH joints: {list(bvh.joint_names)}")
    pos = bvh.positions()[:, [m[j] for j in range(d.num_joints)]] * float(scale)
    if up == "y":
        pos = np.stack([pos[..., 0], -pos[..., 2], pos[..., 1]], axis=-1)
    elif up != "z":
        raise ValueError(f"up must be 'y' or 'z', got {up!r}")
    return np.ascontiguousarray(np.swapaxes(pos, 1, 2))


__all__ = ["BVH", "forward_kinematics", "load_bvh", "parse_bvh", "rig_mapping", "to_skeleton"]
