"""Checks of each photograph as it arrives: exposure, saturation, and whether the light was lit.

Pure functions on arrays. Levels are fractions of the image's full range (the dtype's maximum).
The levels are measured on a regular grid of at most ``SAMPLES`` pixels (every k-th row and column):
what they decide (lit or not, a percentile, a clipped fraction against a 1 % limit) does not need
every pixel of a 36 MP frame, and the session waits for them after every photograph.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import math

import numpy as np

SAMPLES = 1 << 20
"""Largest number of pixels the checks look at."""


def _sampled(image: np.ndarray) -> np.ndarray:
    h, w = image.shape[:2]
    step = max(1, math.ceil(math.sqrt(h * w / SAMPLES)))
    return image[::step, ::step]


@dataclass(frozen=True)
class CheckOptions:
    """Limits of the checks (fractions of full range unless said).

    Attributes
    ----------
    lit_ratio : float
        An image is lit when its mean above the dark frame exceeds this fraction of the median of
        the images accepted so far (a stuck LED leaves the dark frame: ratio ~0).
    min_signal : float
        ... and in any case exceeds this level above the dark frame.
    max_saturated : float
        Largest fraction of pixels with a channel clipped (at 99.5 % of full range) before the image is
        flagged as saturated.
    min_peak : float
        The 99th percentile of the grey image below this is flagged as underexposed.
    """

    lit_ratio: float = 0.2
    min_signal: float = 0.002
    max_saturated: float = 0.01
    min_peak: float = 0.05


@dataclass
class ImageCheck:
    """What :func:`check_image` found: levels (fractions of full range) and the problems."""

    signal: float
    peak: float
    saturated: float
    lit: bool
    problems: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        return {"signal": round(self.signal, 6), "peak": round(self.peak, 6), "saturated": round(self.saturated, 6),
                "lit": self.lit, "problems": list(self.problems)}


def full_range(image: np.ndarray) -> float:
    return float(np.iinfo(image.dtype).max) if np.issubdtype(image.dtype, np.integer) else 1.0


def mean_level(image: np.ndarray) -> float:
    """Mean over pixels and channels (on the sampling grid), as a fraction of full range."""
    return float(np.mean(_sampled(image), dtype=np.float64)) / full_range(image)


def check_image(image: np.ndarray, *, dark: float = 0.0, reference: float | None = None,
                options: CheckOptions | None = None) -> ImageCheck:
    """Check one photograph.

    Parameters
    ----------
    image : (row, col, channel) integer array
    dark : float
        Mean level of the dark frame (every light off), fraction of full range.
    reference : float or None
        Median signal (mean above ``dark``) of the images accepted so far; None for the first.
    options : CheckOptions
    """
    opts = options or CheckOptions()
    full = full_range(image)
    img = _sampled(image if image.ndim == 3 else image[..., None])
    signal = mean_level(img) - dark
    grey = img.mean(axis=-1, dtype=np.float32) / np.float32(full)
    peak = float(np.percentile(grey, 99))
    saturated = float(np.mean(np.any(img >= 0.995 * full, axis=-1)))
    need = opts.min_signal if reference is None else max(opts.min_signal, opts.lit_ratio * reference)
    lit = signal > need
    problems = []
    if not lit:
        problems.append(f"dark: mean {signal:.2%} of full range above the dark frame (needs > {need:.2%}): "
                        "the light did not fire")
    elif peak < opts.min_peak:
        problems.append(f"underexposed: the brightest 1 % of pixels at {peak:.1%} of full range "
                        f"(needs {opts.min_peak:.0%}): open the aperture, lengthen the exposure or raise the ISO")
    if saturated > opts.max_saturated:
        problems.append(f"saturated: {saturated:.1%} of pixels clipped (limit {opts.max_saturated:.0%}): "
                        "shorten the exposure or lower the brightness")
    return ImageCheck(signal=signal, peak=peak, saturated=saturated, lit=lit, problems=problems)
