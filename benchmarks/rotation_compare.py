"""Rotation step inside Algorithm 1: exact (Newton on SO(3)) vs SVD (Procrustes) vs LS (MonoCap).

    python benchmarks/rotation_compare.py      # -> benchmarks/results/rotation_compare.json

60 frames of the shipped CMU example (camera circling the subject), shipped SDM dictionary.
"""

import json
import time
from importlib import resources
from pathlib import Path

import numpy as np

from sdm_jax import Dictionary, lift
from sdm_jax.metrics import pa_mpjpe

with resources.as_file(resources.files("sdm_jax") / "assets" / "example_cmu_walking.npz") as p:
    f = dict(np.load(p, allow_pickle=False))
x2d, gt = f['x2d'][::2], f['pose3d_camera_m'][::2] * 1000
d = Dictionary.default('sdm')
out = {}
for init in ['identity', 'multistart']:
    for rot in ['exact', 'ls', 'svd']:
        t = time.time()
        r = lift(x2d, d, alpha=0.1, beta=10.0, init=init, n_starts=4, rotation=rot, max_iter=1000,
                 bone_prior=None, flip_average=False)
        e = float(np.asarray(pa_mpjpe(r.pose3d_camera, gt)).mean())
        out[f'{init}/{rot}'] = {"pa_mpjpe_mm": e, "objective": float(r.objective.mean()),
                                "converged": float(r.converged.mean()), "wall_s": time.time() - t}
        print(init, rot, out[f'{init}/{rot}'], flush=True)
out_path = Path(__file__).resolve().parent / 'results' / 'rotation_compare.json'
out_path.write_text(json.dumps(out, indent=1))
print('wrote', out_path)
