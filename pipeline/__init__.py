"""tessera's pure kernels: arrays in, arrays out (no dask, no stores, no logging side effects).

File formats live in :mod:`pipeline.io`; the blockwise dask wrappers in :mod:`pipeline.blockwise`.
"""

from importlib.metadata import PackageNotFoundError, version as _version

try:
    __version__ = _version("tessera")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+unknown"

__all__ = ["__version__"]
