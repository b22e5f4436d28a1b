"""Benchmarks behind ``tessera bench``; shared helpers in :mod:`workers.bench.common`.

Every module here is imported when the command line starts (to register its command), so each
imports what only its benchmark needs (the fit, the stitch, dask, OpenCV) inside the benchmark.
"""
