"""sdm_jax: a differentiable JAX implementation of the Shape Decomposition Model (SDM).

Lift 2D human joints to 3D with a sparse global-structure dictionary plus a dense deformation
dictionary (Jiang, Yu, Li, Lei), and the baselines around it.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("sdm_jax")
except PackageNotFoundError:  # running from a source tree that was not installed
    __version__ = "0.0.0+local"

from sdm_jax.solvers.convex import ConvexResult, convex_init, convex_relaxation, prox_spectral_norm
from sdm_jax.solvers.pmp import PMPResult, pmp
from sdm_jax import metrics
from sdm_jax.dictionary import Dictionary
from sdm_jax.lift import LiftResult, lift
from sdm_jax.objective import compose, sdm_objective, sr_objective
from sdm_jax.skeletons import Skeleton, convert, from_coco17, get_skeleton

__all__ = [
    "Dictionary",
    "LiftResult",
    "Skeleton",
    "__version__",
    "compose",
    "convert",
    "from_coco17",
    "get_skeleton",
    "lift",
    "metrics",
    "sdm_objective",
    "sr_objective",
]
