"""Independent references the package is tested against (they import nothing from ``sdm_jax``).

``numpy_sdm``: float64 NumPy/SciPy SDM inference (Algorithm 1 of docs/ALGORITHM.md), also the
CPU baseline of ``benchmarks/throughput.py``.
"""
