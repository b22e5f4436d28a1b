"""Capture sets before the fit: ingested into chunked stacks, colour- and exposure-calibrated.

- :mod:`workers.capture.ingest`: a capture set -> a chunked zarr v3 stack, resumably (``tessera ingest``);
- :mod:`workers.capture.calibrate`: dome, white and exposure calibration (``tessera calibrate``).
"""
