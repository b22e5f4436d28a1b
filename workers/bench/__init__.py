"""Benchmarks behind ``tessera bench``; shared helpers in :mod:`workers.bench.common`."""
