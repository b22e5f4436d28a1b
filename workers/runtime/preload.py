"""Imported by every worker of tessera's local cluster when it starts (dask ``preload``).

The fit's modules (with scipy.linalg, which the solvers load only when first used) and the fused
kernels (:mod:`pipeline.fastfit`, :mod:`pipeline.fastproject`: numba's cached machine code), and
the stitch's tasks (:mod:`workers.campaign.stitch_tasks`, with zarr and the stitcher), are loaded
while the cluster comes up, in parallel with the client's own set-up, instead of inside the first
task of each worker.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg  # noqa: F401  # the solvers' pivoted QR (pipeline.solvers.shared imports it when first used)

import pipeline.blockwise  # noqa: F401
import pipeline.fit  # noqa: F401
import workers.fit.run  # noqa: F401
import workers.capture.ingest  # noqa: F401
import workers.campaign.stitch_pairs  # noqa: F401
import workers.campaign.stitch_tasks  # noqa: F401
from pipeline import fastfit, fastproject
from pipeline.rbf import RBFModel


def _warm() -> None:
    """Load every version of the kernels a fit can call: 8/16-bit samples, each as a contiguous
    block and as a strided view, in either working precision (numba compiles one version per
    argument type; the first load in a process takes ~0.4 s, each further one ~0.01 s)."""
    if fastfit.available():
        lights = np.eye(3)[[0, 1, 2, 0, 1, 2]] * 0.5 + np.array([0, 0, 0.8])
        lights /= np.linalg.norm(lights, axis=1, keepdims=True)
        model = RBFModel(lights, 0.3, 1e-2, np.zeros((6, 1)), np.zeros((2, 6, 1)))
        for dtype in (np.uint16, np.uint8):
            fastfit.max_channel_sum(np.zeros((2, 3), dtype))
            block = np.full((6, 2, 2, 1), 100, dtype=dtype)
            for raw in (block.reshape(6, 4, 1), block[:, :1].reshape(6, 2, 1)):  # contiguous, strided
                for ft in (np.float32, np.float64):
                    fastfit.fused_fit(raw, scale=1000.0, sat_level=1e9, shadow_floor=0.0, X=np.zeros((6, 6), ft),
                                      A=np.zeros((6, 6), ft), lut=np.zeros(1 << (8 * np.dtype(dtype).itemsize), ft),
                                      Xps=np.zeros((3, 6), ft), lights=lights.astype(ft), do_ps=True, gamma=0.7,
                                      gloss_detect=0.1, glossy_all=True, thresholds=None, gloss_classes=None,
                                      n_classes=3)
                fastproject.project_samples(raw, model, scale=1000.0, shadow_floor=0.0, ridge=1e-3)


_warm()
