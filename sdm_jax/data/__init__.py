"""Dataset readers and projections. Every 3D array handed to lifting is ``(F, 3, P)``.

File readers return arrays as stored (``(N, J, 3)``); :func:`to_fcp` converts them, and the
``load_sequences`` functions return :class:`MocapSequence` records already in ``(F, 3, P)``.
"""

from sdm_jax.data import bvh, cmu, h36m, humaneva, projection
from sdm_jax.data._common import MocapSequence, action_of, from_fcp, to_fcp
from sdm_jax.data.bvh import BVH, load_bvh, parse_bvh, rig_mapping, to_skeleton
from sdm_jax.data.h36m import Camera, camera_views, load_cameras
from sdm_jax.data.projection import (
    add_noise_2d,
    fit_camera_dlt,
    orbit_orthographic,
    orbit_rotations,
    perspective,
    world_to_camera,
)

__all__ = [
    "BVH",
    "Camera",
    "MocapSequence",
    "action_of",
    "add_noise_2d",
    "bvh",
    "camera_views",
    "cmu",
    "fit_camera_dlt",
    "from_fcp",
    "h36m",
    "humaneva",
    "load_bvh",
    "load_cameras",
    "orbit_orthographic",
    "orbit_rotations",
    "parse_bvh",
    "perspective",
    "projection",
    "rig_mapping",
    "to_fcp",
    "to_skeleton",
    "world_to_camera",
]
