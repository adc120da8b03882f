"""Benchmarks that print their figures (docs/performance.md); each runs from the repository root as
``python -m bench.NAME``. What several of them share is in :mod:`bench.common`.

Nothing here may import more than the standard library: ``python -m bench.gpu_wheels`` runs on any Python.
"""
