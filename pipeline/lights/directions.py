r"""Light directions from highlights: the sphere normal at a highlight, the mirror law, and how sure.

.. math::

    \mathbf{n} = \left(\frac{h_x - c_x}{r}, -\frac{h_y - c_y}{r},
                 \sqrt{1 - n_x^2 - n_y^2}\right), \qquad
    \mathbf{l} = 2 (\mathbf{n} \cdot \mathbf{V}) \mathbf{n} - \mathbf{V}

(orthographic, ``V = (0, 0, 1)``); with a known focal length the sphere is placed in 3-D from its
outline and the highlight ray is intersected with it (:func:`highlight_normal`). Every direction
is computed once, with the model chosen, and raised to the horizon when the highlight puts it
below. :func:`direction_uncertainty` gives each one's angular uncertainty in degrees.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.errors import CalibrationError, ParameterError
from pipeline.lights.geometry import VIEWER, clamp_to_horizon, reflect, unit
from pipeline.lights.highlights import Highlight, find_highlight
from pipeline.lights.spheres import Sphere

COVERAGE = 0.90
"""The reported uncertainty is the radius that holds the true direction with this probability."""

COVERAGE_FACTOR = 2.146
"""Radius of the ``COVERAGE`` quantile of a 2-D isotropic Gaussian error, in standard deviations
(``sqrt(-2 ln(1 - 0.90))``)."""

POSITION_FLOOR_PX = 0.05
"""A highlight position's error that no noise estimate shows (the pixel grid's sampling of the lobe,
its asymmetry under foreshortening, a lamp's extent, JPEG blocking). Of 0.03, 0.05 and 0.08 px, the
smallest for which every simulated set of the localiser bench (clipped, bloom, elongated lamp,
JPEG, unclipped; r = 40 px, sphere found) had its true error within the uncertainty for >= 90% of
its images (0.03: 89% in two sets; 0.05: 94% at least, 98% pooled)."""

GIVEN_SPHERE_PX = 0.3
"""Standard deviation assumed for a sphere centre and radius used exactly as given (not refined)."""


@dataclass
class SphereLights:
    """Directions measured on one sphere: ``(light, 3)`` unit vectors and per-light data.

    ``uncertainty`` (light,) is each direction's angular uncertainty in degrees (the radius that
    holds the true direction with probability :data:`COVERAGE`), 0 where no highlight was found.
    """

    sphere: Sphere
    directions: np.ndarray  # (N, 3) float64
    normals: np.ndarray  # (N, 3) sphere normals at the highlights
    highlights: list[Highlight | None]
    confidence: np.ndarray  # (N,) float64, 0 where no highlight
    found: np.ndarray  # (N,) bool
    uncertainty: np.ndarray | None = None  # (N,) degrees
    warnings: list[str] = field(default_factory=list)

    def weights(self) -> np.ndarray:
        """(light,) weights of the directions for combining spheres: ``1 / uncertainty^2``, 0 unfound."""
        unc = np.ones(len(self.found)) if self.uncertainty is None else np.maximum(self.uncertainty, 0.05)
        return np.where(self.found, 1.0 / unc**2, 0.0)

    def subset(self, keep: np.ndarray) -> "SphereLights":
        """The lights where ``keep`` is True, in order."""
        keep = np.asarray(keep, bool)
        unc = None if self.uncertainty is None else self.uncertainty[keep]
        return SphereLights(self.sphere, self.directions[keep], self.normals[keep],
                            [h for h, k in zip(self.highlights, keep) if k], self.confidence[keep],
                            self.found[keep], unc, list(self.warnings))



def highlight_normal(
    hx: float,
    hy: float,
    sphere: Sphere,
    *,
    focal_length: float | None = None,
    image_shape: tuple[int, int] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Sphere normal and viewer direction at a highlight.

    Orthographic (``focal_length`` None): ``n = ((hx - cx) / r, (cy - hy) / r, sqrt(1 - ...))`` and
    ``V = (0, 0, 1)``. Perspective: the principal point is the image centre; the rays to the
    sphere's outline (its fitted ellipse, else its circle) form a cone whose axis points at the
    sphere's centre and whose half-angle ``theta`` gives its distance, ``1 / sin(theta)`` radii;
    the highlight ray is intersected with that unit sphere and ``V`` points back along the ray.

    Returns
    -------
    n, v : (3,) float64 arrays
    """
    if focal_length is None:
        nx = (hx - sphere.cx) / sphere.r
        ny = (sphere.cy - hy) / sphere.r
        rho2 = nx * nx + ny * ny
        if rho2 > 1.0:
            s = 1.0 / np.sqrt(rho2)
            nx, ny, rho2 = nx * s, ny * s, 1.0
        return np.array([nx, ny, np.sqrt(1.0 - rho2)]), VIEWER.copy()
    if focal_length <= 0:
        raise ParameterError(f"focal_length={focal_length}: must be positive (pixels)")
    if image_shape is None:
        raise ParameterError("image_shape is needed with focal_length (the principal point is the image centre)")
    h, w = image_shape
    px, py = (w - 1) / 2.0, (h - 1) / 2.0
    f = float(focal_length)

    def ray(x, y):
        return unit(np.array([x - px, py - y, -f], dtype=np.float64))

    # the silhouette is a cone around the ray to the sphere's centre: every rim ray q makes the
    # same angle theta with its axis a, so q . (a / cos theta) = 1 is linear in a / cos theta
    rim = np.array([ray(x, y) for x, y in rim_points(sphere, 64)])
    b_vec, *_ = np.linalg.lstsq(rim, np.ones(len(rim)), rcond=None)
    cos_t = 1.0 / np.linalg.norm(b_vec)
    axis = b_vec * cos_t
    theta = float(np.arccos(np.clip(cos_t, -1.0, 1.0)))
    if not (np.isfinite(theta) and 1e-6 < theta < np.pi / 2):
        raise CalibrationError(
            f"sphere ({sphere.cx:.1f}, {sphere.cy:.1f}) r={sphere.r:.1f}: its outline is not a cone from the "
            f"camera with focal length {f:g} px; check --focal-length and the sphere")
    centre = axis / np.sin(theta)
    dh = ray(hx, hy)
    b = float(dh @ centre)
    disc = b * b - (centre @ centre - 1.0)
    t = b - np.sqrt(max(disc, 0.0))
    n = unit(t * dh - centre)
    return n, -dh


def rim_points(sphere: Sphere, n: int = 64) -> np.ndarray:
    """``(n, 2)`` points ``(x, y)`` on the sphere's outline: its ellipse when fitted, else its circle."""
    t = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    if sphere.ellipse is None:
        return np.column_stack([sphere.cx + sphere.r * np.cos(t), sphere.cy + sphere.r * np.sin(t)])
    ex, ey, a, b, ang = sphere.ellipse
    ca, sa = np.cos(np.radians(ang)), np.sin(np.radians(ang))
    u, v = a * np.cos(t), b * np.sin(t)
    return np.column_stack([ex + u * ca - v * sa, ey + u * sa + v * ca])


def direction_uncertainty(highlight: Highlight, sphere: Sphere, normal: np.ndarray) -> float:
    r"""Angular uncertainty (degrees) of the direction from one highlight, at :data:`COVERAGE`.

    The highlight's position error (its noise, half the distance between the two localisers, and
    :data:`POSITION_FLOOR_PX`) and the sphere's centre error (the rim fit's RMS over the square
    root of half its points; :data:`GIVEN_SPHERE_PX` for a sphere used as given) turn the normal
    by ``1 / (r n_z)`` radians per pixel along the radius (the foreshortened direction); the radius'
    error by ``tan(theta) / r``; the reflected light turns twice as far as the normal.

    .. math::

        \sigma_l = 2 \sqrt{\frac{\sigma_h^2 + \sigma_c^2}{(r\, n_z)^2}
                    + \left(\frac{\tan\theta\, \sigma_r}{r}\right)^2}, \qquad
        u = 2.146\, \sigma_l
    """
    if sphere.rim_points > 0:
        sigma_c = sphere.rim_rms / np.sqrt(0.5 * sphere.rim_points) + 0.02
        sigma_r = sphere.rim_rms / np.sqrt(sphere.rim_points) + 0.02
    else:
        sigma_c = sigma_r = GIVEN_SPHERE_PX
    sigma_h2 = highlight.sigma_px**2 + (0.5 * highlight.disagreement_px) ** 2 + POSITION_FLOOR_PX**2
    nz = max(float(normal[2]), 0.2)
    tan_t = np.sqrt(max(1.0 - nz * nz, 0.0)) / nz
    sigma_n = np.sqrt((sigma_h2 + sigma_c**2) / (sphere.r * nz) ** 2 + (tan_t * sigma_r / sphere.r) ** 2)
    return float(np.degrees(COVERAGE_FACTOR * 2.0 * sigma_n))


def sphere_directions(
    images,
    sphere: Sphere,
    *,
    median: np.ndarray | None = None,
    names: list[str] | None = None,
    saturation: float | None = None,
    focal_length: float | None = None,
    image_shape: tuple[int, int] | None = None,
    offset: tuple[float, float] = (0.0, 0.0),
    method: str = "auto",
    skip_unlit: bool = False,
) -> SphereLights:
    """Light directions of every image from the highlights on one sphere.

    Parameters
    ----------
    images : sequence of (row, col[, channel]) arrays, or a (light, row, col[, channel]) array
        The images, or crops of them around the sphere (then ``offset`` places the crop).
    sphere : Sphere
        In the images' (crop's) coordinates.
    median : array, optional
        The median image, subtracted before the highlight search.
    names : list of str, optional
        Image names for messages.
    saturation : float, optional
        Clipping level (dtype maximum for integer images).
    focal_length : float, optional
        Focal length in pixels: perspective model; orthographic when None.
    image_shape : (H, W), optional
        The whole image's size (the perspective model's principal point is its centre); the
        images' own size when None.
    offset : (x, y)
        Where the crop's origin is in the whole image.
    method : str
        The highlight localiser (:func:`pipeline.lights.highlights.find_highlight`).
    skip_unlit : bool
        Leave out images with no highlight (``found`` False, direction (0, 0, 1)) instead of raising.

    Returns
    -------
    SphereLights
        With the sphere, highlights and normals in the whole image's coordinates.

    Raises
    ------
    CalibrationError
        Naming the images without a highlight (unless ``skip_unlit``) or a saturated sphere.
    """
    n_img = len(images)
    names = names or [f"image {i}" for i in range(n_img)]
    whole = sphere.shifted(*offset)
    shape = tuple(image_shape) if image_shape is not None else np.asarray(images[0]).shape[:2]
    dirs = np.tile(VIEWER, (n_img, 1))
    normals = np.tile(VIEWER, (n_img, 1))
    conf, unc = np.zeros(n_img), np.zeros(n_img)
    found = np.zeros(n_img, bool)
    hls: list[Highlight | None] = []
    missing, warns = [], []
    for i in range(n_img):
        hl = find_highlight(images[i], sphere, background=median, saturation=saturation, method=method,
                            name=names[i], offset=offset)
        if hl is None:
            hls.append(None)
            missing.append(names[i])
            continue
        hl = hl.shifted(*offset)
        hls.append(hl)
        n, v = highlight_normal(hl.x, hl.y, whole, focal_length=focal_length, image_shape=shape)
        light, below = clamp_to_horizon(reflect(n, v))
        if below > 0:
            warns.append(f"{names[i]}: the highlight gives a light {below:.1f} deg below the horizon; clamped to it")
        dirs[i], normals[i], conf[i], found[i] = light, n, hl.confidence, True
        unc[i] = direction_uncertainty(hl, whole, n) + below
    if missing:
        warns.append(_left_out(missing, whole, skip_unlit))
    return SphereLights(whole, dirs, normals, hls, conf, found, unc, warns)


def _left_out(missing: list[str], whole: Sphere, skip_unlit: bool) -> str:
    """The warning naming the images without a highlight; refused unless ``skip_unlit``."""
    if not skip_unlit:
        shown = ", ".join(missing[:5]) + (f" and {len(missing) - 5} more" if len(missing) > 5 else "")
        raise CalibrationError(
            f"no highlight found on the sphere at ({whole.cx:.0f}, {whole.cy:.0f}) in {shown}; "
            "check that the light was on, or pass --skip-unlit to leave them out")
    return f"left out (no highlight): {', '.join(missing)}"
