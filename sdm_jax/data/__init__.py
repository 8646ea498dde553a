"""Dataset readers and projections. Every 3D array handed to lifting is ``(F, 3, P)``.

File readers return arrays as stored (``(N, J, 3)``); :func:`to_fcp` converts them, and the
``load_sequences`` functions return :class:`MocapSequence` records already in ``(F, 3, P)``.
"""

from sdm_jax.data import bvh, cmu, h36m, humaneva, projection
from sdm_jax.data._common import MocapSequence, action_of, from_fcp, to_fcp
from sdm_jax.data.bvh import BVH, load_bvh, parse_bvh, rig_mapping, to_skeleton
from sdm_jax.data.h36m import Camera, camera_views, load_cameras
from sdm_jax.data.projection import (add_noise_2d, orbit_orthographic, orbit_rotations,
                                     perspective, world_to_camera)

__all__ = [
    "bvh", "cmu", "h36m", "humaneva", "projection",
    "MocapSequence", "action_of", "to_fcp", "from_fcp",
    "BVH", "load_bvh", "parse_bvh", "rig_mapping", "to_skeleton",
    "Camera", "load_cameras", "camera_views",
    "world_to_camera", "perspective", "orbit_rotations", "orbit_orthographic", "add_noise_2d",
]
