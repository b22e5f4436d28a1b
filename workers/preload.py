"""Imported by every worker of tessera's local cluster when it starts (dask ``preload``).

The fit's modules and the fused kernel (:mod:`pipeline.fastfit`, numba's cached machine code)
are loaded while the cluster comes up, in parallel with the client's own set-up, instead of
inside the first task of each worker.
"""

from __future__ import annotations

import numpy as np

import pipeline.blockwise  # noqa: F401
import pipeline.fit  # noqa: F401
import workers.fit  # noqa: F401
import workers.ingest  # noqa: F401
from pipeline import fastfit


def _warm() -> None:
    if fastfit.available():
        raw = np.full((1, 6, 1), 1000, dtype=np.uint16)
        lights = np.eye(3)[[0, 1, 2, 0, 1, 2]] * 0.5 + np.array([0, 0, 0.8])
        lights /= np.linalg.norm(lights, axis=1, keepdims=True)
        for dtype in (np.uint16, np.uint8):  # the two specialisations an image set can need
            fastfit.max_channel_sum(np.zeros((2, 3), dtype))
            fastfit.fused_fit(raw.astype(dtype), scale=1000.0, sat_level=1e9, shadow_floor=0.0, X=np.zeros((6, 6)),
                              A=np.zeros((6, 6)), lut=np.zeros(1 << (8 * np.dtype(dtype).itemsize)),
                              Xps=np.zeros((3, 6)), lights=lights, do_ps=True, gamma=0.7, gloss_detect=0.1,
                              glossy_all=True, thresholds=None, gloss_classes=None, n_classes=3)


_warm()
