"""Light calibration from the images: black glossy spheres, highlights, directions, near lights.

The field's standard (thesis §3.6.3): a black glossy sphere in the frame. The kernels, by subject:

- :mod:`~pipeline.lights.spheres`: dark round discs in the median over the lights, rims to sub-pixel;
- :mod:`~pipeline.lights.detect`: which disc is a sphere, by its highlights (one compact highlight
  per image, moving as a sphere's would);
- :mod:`~pipeline.lights.highlights`: a highlight to a tenth of a pixel, clipped or not;
- :mod:`~pipeline.lights.directions`: the mirror law, perspective or not, and each direction's
  angular uncertainty;
- :mod:`~pipeline.lights.near`: near-light positions (triangulation) and per-pixel light fields;
- :mod:`~pipeline.lights.spherefree`: directions without a sphere (uncalibrated photometric stereo);
- :mod:`~pipeline.lights.geometry`: vectors, the mirror law, angles.

Everything here is a pure kernel: arrays in, arrays out. The names below are the package's API.

References
----------
.. [1] Malzbender, Gelb, Wolters, "Polynomial texture maps", SIGGRAPH 2001.
"""

from pipeline.lights.detect import SphereEvidence, SphereSearch, find_spheres, rank_spheres, search_spheres
from pipeline.lights.directions import (
    COVERAGE,
    SphereLights,
    direction_uncertainty,
    highlight_normal,
    rim_points,
    sphere_directions,
)
from pipeline.lights.geometry import VIEWER, angular_error, clamp_to_horizon, grey, reflect, unit
from pipeline.lights.highlights import HIGHLIGHT_SEARCH, LOCALISERS, MIN_HIGHLIGHT_SNR, Highlight, find_highlight
from pipeline.lights.near import (
    NearLightField,
    highlight_points,
    near_light_field,
    near_lights,
    position_from_distance,
    sphere_centre_3d,
    triangulate,
    vignetting,
)
from pipeline.lights.spheres import Disc, Sphere, dark_discs, fit_circle_algebraic, refine_sphere
from pipeline.lights.spherefree import ASSUMPTIONS, SphereFreeEstimate, estimate_directions

__all__ = [
    "ASSUMPTIONS", "COVERAGE", "Disc", "HIGHLIGHT_SEARCH", "Highlight", "LOCALISERS", "MIN_HIGHLIGHT_SNR",
    "NearLightField", "Sphere", "SphereEvidence", "SphereFreeEstimate", "SphereSearch", "search_spheres", "SphereLights", "VIEWER",
    "angular_error", "clamp_to_horizon", "dark_discs", "direction_uncertainty", "estimate_directions",
    "find_highlight", "find_spheres", "fit_circle_algebraic", "grey", "highlight_normal", "highlight_points",
    "near_light_field", "near_lights", "position_from_distance", "rank_spheres", "refine_sphere", "reflect",
    "rim_points", "sphere_centre_3d", "sphere_directions", "triangulate", "unit", "vignetting",
]
