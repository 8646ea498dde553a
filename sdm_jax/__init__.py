"""sdm_jax: a differentiable JAX implementation of the Shape Decomposition Model (SDM).

Lift 2D human joints to 3D with a sparse global-structure dictionary plus a dense deformation
dictionary (Jiang, Yu, Li, Lei), and the baselines around it.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("sdm_jax")
except PackageNotFoundError:  # running from a source tree that was not installed
    __version__ = "0.0.0+local"

from sdm_jax import data, depth, io, metrics
from sdm_jax.adjoint import Implicit, Unrolled
from sdm_jax.augment import definition_map, jitter_definitions, mirror, random_definition_maps
from sdm_jax.dictionary import DEFAULT_ALPHA, DEFAULT_BETA, DEFAULT_INIT, Dictionary
from sdm_jax.finetune import fit_start
from sdm_jax.implicit import DiffSolution, solve_differentiable
from sdm_jax.learn import (
    align_to_reference,
    encode,
    learn_dictionary,
    prepare_training_poses,
    reconstruction_error,
)
from sdm_jax.lift import (
    LiftOptions,
    LiftResult,
    concat_results,
    depth_logits,
    learned_cameras,
    lift,
    lift_parallel,
    lift_sequence,
    lift_stream,
    mean_shape,
    mean_shape_cameras,
    resolved_bone_prior,
    uses_depth_order,
    uses_flip_average,
)
from sdm_jax.metrics import mpjpe, n_mpjpe, pa_mpjpe
from sdm_jax.nn import SDMLayer
from sdm_jax.objective import compose, sdm_objective, sr_objective
from sdm_jax.protocols import build_protocol, evaluate
from sdm_jax.skeletons import (
    SKELETONS,
    Skeleton,
    bone_lengths,
    bone_proportions,
    convert,
    from_coco17,
    get_skeleton,
)
from sdm_jax.solvers.convex import ConvexResult, convex_init, convex_relaxation, prox_spectral_norm
from sdm_jax.solvers.pmp import PMPResult, pmp
from sdm_jax.solvers.rotation import shape_camera

__all__ = [
    "DEFAULT_ALPHA",
    "DEFAULT_BETA",
    "DEFAULT_INIT",
    "SKELETONS",
    "ConvexResult",
    "Dictionary",
    "DiffSolution",
    "Implicit",
    "LiftOptions",
    "LiftResult",
    "PMPResult",
    "SDMLayer",
    "Skeleton",
    "Unrolled",
    "__version__",
    "align_to_reference",
    "bone_lengths",
    "bone_proportions",
    "build_protocol",
    "compose",
    "concat_results",
    "convert",
    "convex_init",
    "convex_relaxation",
    "data",
    "definition_map",
    "depth",
    "depth_logits",
    "encode",
    "evaluate",
    "fit_start",
    "from_coco17",
    "get_skeleton",
    "io",
    "jitter_definitions",
    "learn_dictionary",
    "learned_cameras",
    "lift",
    "lift_parallel",
    "lift_sequence",
    "lift_stream",
    "mean_shape",
    "mean_shape_cameras",
    "metrics",
    "mirror",
    "mpjpe",
    "n_mpjpe",
    "pa_mpjpe",
    "pmp",
    "prepare_training_poses",
    "prox_spectral_norm",
    "random_definition_maps",
    "reconstruction_error",
    "resolved_bone_prior",
    "sdm_objective",
    "shape_camera",
    "solve_differentiable",
    "sr_objective",
    "uses_depth_order",
    "uses_flip_average",
]
