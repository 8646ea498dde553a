"""Build the shipped example: a CMU test walking sequence seen by the paper's circling camera.

CMU mocap is free to redistribute, so this small file ships in the package and feeds the
README's main job (``sdm demo``). Run from the repo root with ../shared present::

    python scripts/make_example.py
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from sdm_jax.data.cmu import load_sequences
from sdm_jax.data.projection import orbit_orthographic

root = Path(__file__).resolve().parents[1]
shared = root.parent / "shared" / "data" / "cmu" / "positions_3d.npz"
if not shared.is_file():
    sys.exit(f"needs {shared}")
seq = next(s for s in load_sequences(shared, split="test", actions=["walking"]))
poses = seq.positions[::3][:120]                       # (F, 3, 15) metres, 40 Hz
x2d, cam, Q = orbit_orthographic(poses)               # one full turn around the subject
x2d_px = 500.0 + 400.0 * x2d                          # a 1000x1000 "image", y down
np.savez_compressed(
    root / "sdm_jax" / "assets" / "example_cmu_walking.npz",
    x2d=x2d_px.astype(np.float32), pose3d_camera_m=cam.astype(np.float32),
    rotation=Q.astype(np.float32), source=np.array(f"CMU {seq.key}, every 3rd frame"),
    skeleton=np.array("cmu15"))
print("wrote example:", x2d_px.shape)
