"""CRC-32 of an array's bytes, as ``zlib.crc32`` gives it (same polynomial, same values).

Computed by libdeflate (``imagecodecs.deflate_crc32``), which uses the CPU's carry-less multiply:
0.45 ms for 6.3 MB where zlib takes 3.5 ms (median of 9, this machine). The fit checks every
block it writes and the ingest every band, so this is per sample of a job. zlib where the codec
is missing from the installed imagecodecs.
"""

from __future__ import annotations

import zlib

import numpy as np

__all__ = ["crc32"]

try:
    from imagecodecs import deflate_crc32 as _crc32
except ImportError:  # pragma: no cover - an imagecodecs built without libdeflate
    _crc32 = zlib.crc32


def crc32(a: np.ndarray) -> int:
    """CRC-32 of the C-order bytes of ``a`` (copied only if ``a`` is not contiguous)."""
    return int(_crc32(np.ascontiguousarray(a)))
