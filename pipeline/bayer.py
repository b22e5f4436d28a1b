"""The names of Bayer mosaics' layouts and of their demosaics, without the arithmetic.

:mod:`pipeline.demosaic` (numba kernels, OpenCV) does the work; the option models, the raw
reader and the DNG writer need only these names, and importing this module loads nothing.
"""

from __future__ import annotations

__all__ = ["LAYOUTS", "METHODS"]

#: Every method of :func:`pipeline.demosaic.demosaic`
METHODS = ("bilinear", "ea", "vng", "menon")
#: The 2 x 2 Bayer layouts, each named by its first block row by row (``RGGB``: R at (0, 0), B at (1, 1))
LAYOUTS = ("RGGB", "BGGR", "GRBG", "GBRG")
