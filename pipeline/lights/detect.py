"""Which dark disc is a sphere: the one whose highlights behave as a sphere's.

A mosaic has many dark round discs (near-black tesserae, shadows of holes). A black glossy sphere
is the one that also carries **one compact highlight in every image**, and whose highlights move
as a sphere's would: the directions they imply by the mirror law spread over the hemisphere, and
where the lights are known (a ``.lp`` beside the images) images whose lights are close imply close
directions. A flat glossy tessera lights up, whole, under one or two lights only; a dark matte
disc never does; noise and JPEG artefacts on a dark disc are faint (:data:`BRIGHT`). :func:`rank_spheres` measures that evidence for each disc, :func:`search_spheres`
picks the spheres by it and says why.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.errors import CalibrationError, ParameterError
from pipeline.lights.geometry import VIEWER, angular_error, grey, reflect
from pipeline.lights.highlights import find_highlight
from pipeline.lights.spheres import Disc, Sphere, dark_discs, refine_sphere

MIN_EVIDENCE = 0.5
"""A disc is a sphere when its evidence (the product of the terms of :class:`SphereEvidence`)
reaches this: e.g. a compact highlight in 60% of the images, spread and consistent."""

EQUALLY_LIKELY = 0.9
"""Two discs whose evidence is within this ratio cannot be told apart."""

COMPACT = 0.05
"""A compact highlight covers at most this fraction of the disc (a lit flat tessera fills it)."""

BRIGHT = 0.25
"""A sphere's highlight (a mirror image of the lamp) stands at least this fraction of the image's
99.9th percentile above the sphere's shading; compression artefacts and noise on a dark disc do not."""

SPREAD_DEG = 15.0
"""Implied directions whose RMS angle from their mean reaches this count as spread out."""


@dataclass(frozen=True)
class SphereEvidence:
    """What the images say about one dark disc.

    ``lit`` images of ``images`` show one compact highlight on it; ``spread_deg`` is the RMS angle
    of the directions those highlights imply (mirror law) from their mean; ``consistency`` the share
    of images whose implied direction is as far from that of the image with the nearest known light
    as the two known lights are apart (None without known lights). ``score = lit / images * min(1, spread_deg / SPREAD_DEG) * consistency``.
    """

    disc: Disc
    lit: int
    images: int
    spread_deg: float
    consistency: float | None
    score: float

    def reason(self) -> str:
        """One line: the evidence in words."""
        text = (f"({self.disc.cx:.0f}, {self.disc.cy:.0f}) r={self.disc.r:.0f}: a compact highlight in {self.lit} "
                f"of {self.images} images, implied directions spread {self.spread_deg:.0f} deg")
        if self.consistency is not None:
            text += f", {100 * self.consistency:.0f}% consistent with the known lights"
        return text + f"; evidence {self.score:.2f}"

    def to_dict(self) -> dict:
        return {"disc": self.disc.to_dict(), "lit": self.lit, "images": self.images,
                "spread_deg": round(self.spread_deg, 2),
                "consistency": None if self.consistency is None else round(self.consistency, 3),
                "score": round(self.score, 4), "reason": self.reason()}


@dataclass(frozen=True)
class SphereSearch:
    """The spheres chosen (refined at the rim), every candidate's evidence (best first), and why."""

    spheres: list[Sphere]
    candidates: list[SphereEvidence]
    why: str


def rank_spheres(
    stack: np.ndarray,
    discs: list[Disc],
    *,
    median: np.ndarray | None = None,
    known_lights: np.ndarray | None = None,
    saturation: float | None = None,
) -> list[SphereEvidence]:
    """The evidence of each disc being a sphere, best first.

    Parameters
    ----------
    stack : (light, row, col) or (light, row, col, channel) array
        The images (linear values), at the resolution the discs were found in.
    discs : list of Disc
    median : (row, col) array, optional
        The median over the lights (computed when None).
    known_lights : (light, 3) array, optional
        The lights' directions when known (the set's ``.lp``): adds the consistency term.
    saturation : float, optional
        The clipping level (the dtype's maximum for integer stacks).

    Returns
    -------
    list of SphereEvidence
    """
    st = np.asarray(stack)
    if st.ndim not in (3, 4):
        raise ParameterError(f"stack: expected (light, row, col[, channel]), got shape {st.shape}")
    if saturation is None and np.issubdtype(st.dtype, np.integer):
        saturation = float(np.iinfo(st.dtype).max)
    g = st.astype(np.float32).mean(axis=3) if st.ndim == 4 else st.astype(np.float32)
    med = np.median(g, axis=0) if median is None else grey(median)
    if known_lights is not None and len(known_lights) != len(g):
        raise ParameterError(f"known_lights: {len(known_lights)} directions for {len(g)} images")
    out = [_evidence(g, med, d, known_lights, saturation) for d in discs]
    return sorted(out, key=lambda e: (-e.score, -e.disc.r))


def _evidence(g, med, disc: Disc, known, saturation) -> SphereEvidence:
    n, h, w = g.shape
    m = 1.1 * disc.r + 2
    y0, y1 = max(0, int(disc.cy - m)), min(h, int(np.ceil(disc.cy + m)) + 1)
    x0, x1 = max(0, int(disc.cx - m)), min(w, int(np.ceil(disc.cx + m)) + 1)
    sphere = Sphere(disc.cx - x0, disc.cy - y0, disc.r)
    crop, bg = g[:, y0:y1, x0:x1], med[y0:y1, x0:x1]
    bright = BRIGHT * np.percentile(g.reshape(n, -1), 99.9, axis=1)
    implied = np.full((n, 3), np.nan)
    for i in range(n):
        try:
            hl = find_highlight(crop[i], sphere, background=bg, saturation=saturation, method="plateau")
        except (CalibrationError, ParameterError):
            continue
        if hl is None or hl.second_ratio > 0.5 or hl.area > COMPACT * np.pi * disc.r**2 or hl.peak < bright[i]:
            continue
        nx, ny = (hl.x - sphere.cx) / sphere.r, (sphere.cy - hl.y) / sphere.r
        implied[i] = reflect(np.array([nx, ny, np.sqrt(max(1.0 - nx * nx - ny * ny, 0.0))]), VIEWER)
    lit = ~np.isnan(implied[:, 0])
    spread = consistency = None
    if lit.sum() >= 2:
        mean = implied[lit].mean(axis=0)
        spread = float(np.sqrt(np.mean(angular_error(implied[lit], mean[None]) ** 2)))
    if known is not None:
        consistency = _consistency(implied, lit, np.asarray(known, float))
    spread = spread or 0.0
    score = lit.mean() * min(1.0, spread / SPREAD_DEG) * (1.0 if consistency is None else consistency)
    return SphereEvidence(disc, int(lit.sum()), n, spread, consistency, float(score))


def _consistency(implied, lit, known) -> float:
    """Share of lit images whose implied direction is as far from the nearest known light's image's
    as the known lights are apart (within a quarter and 5 deg): a sphere's highlights move with the
    lights, artefacts on a tessera do not."""
    idx = np.flatnonzero(lit)
    if len(idx) < 2:
        return 0.0
    k = known[idx]
    apart = angular_error(k[:, None], k[None])
    np.fill_diagonal(apart, np.inf)
    j = np.argmin(apart, axis=1)
    near = apart[np.arange(len(idx)), j]
    implied_apart = angular_error(implied[idx], implied[idx[j]])
    return float(np.mean(np.abs(implied_apart - near) <= 0.25 * near + 5.0))


def search_spheres(
    stack: np.ndarray,
    *,
    median: np.ndarray | None = None,
    count: int | None = None,
    min_radius: float = 8.0,
    max_radius: float | None = None,
    rim_image: np.ndarray | None = None,
    known_lights: np.ndarray | None = None,
    saturation: float | None = None,
) -> SphereSearch:
    """Find the black spheres of a capture set by what a sphere is.

    The dark round discs of the median image (:func:`pipeline.lights.spheres.dark_discs`) are
    ranked by their highlights (:func:`rank_spheres`); every disc whose evidence reaches
    :data:`MIN_EVIDENCE` is a sphere (the best ``count`` when given), refined at its rim.

    Parameters
    ----------
    stack : (light, row, col[, channel]) array, or one (row, col) image
        The images (linear values; a decimated copy is enough). Given one image only, the discs
        are ranked by size and roundness alone (there are no highlights to judge by).
    median : array, optional
        Their per-pixel median (computed when None).
    count : int, optional
        How many spheres to return; every sphere found when None.
    min_radius, max_radius : float
        Radius range in pixels (``max_radius``: a third of the shorter side by default).
    rim_image : array, optional
        The image the rims are refined in; default the maximum over the lights, which shows the
        surround lit from every side (the sharpest rim, and a touching dark tessera's edge apart
        from the sphere's more often than in the median or the 90th percentile).
    known_lights : (light, 3) array, optional
        Known directions (a ``.lp``), for the consistency term.
    saturation : float, optional
        Clipping level.

    Returns
    -------
    SphereSearch
        Spheres sorted by column then row.

    Raises
    ------
    CalibrationError
        No dark round disc; no disc with a sphere's highlights; fewer spheres than ``count``; more
        equally likely spheres than ``count``.
    """
    st = np.asarray(stack)
    if st.ndim == 2:  # one image (a live watcher's darkest so far): no highlights to judge by
        return _by_shape(st, count=count, min_radius=min_radius, max_radius=max_radius, rim_image=rim_image)
    if median is None:
        median = np.median(st, axis=0)
    discs = dark_discs(median, min_radius=min_radius, max_radius=max_radius)
    hint = "give it with --sphere CX CY R, or estimate the lights without a sphere with --sphere-free"
    if not discs:
        top = max_radius if max_radius is not None else min(grey(median).shape) / 3.0
        raise CalibrationError(f"no sphere found: no dark round disc of radius {min_radius:g}-{top:g} px in the "
                               f"median image; {hint}")
    ranked = rank_spheres(st, discs, median=median, known_lights=known_lights, saturation=saturation)
    passing = [e for e in ranked if e.score >= MIN_EVIDENCE]
    if not passing:
        raise CalibrationError(
            f"no sphere found: none of the {len(ranked)} dark round discs carries one compact highlight per image "
            f"(best {ranked[0].reason()}); {hint}")
    if count is not None:
        passing = _best_count(passing, count)
    rim = st.max(axis=0) if rim_image is None else rim_image
    spheres = [refine_sphere(rim, e.disc.cx, e.disc.cy, e.disc.r) for e in passing]
    losers = [e for e in ranked if e not in passing]
    why = "; ".join(f"sphere {e.reason()}" for e in passing)
    if losers:
        why += f"; next best {losers[0].reason()}"
    order = sorted(range(len(spheres)), key=lambda k: (spheres[k].cx, spheres[k].cy))
    return SphereSearch([spheres[k] for k in order], ranked, why)


def _best_count(passing: list, count: int) -> list:
    """The ``count`` best of the passing discs; refused when fewer pass or the next is as likely."""
    if len(passing) < count:
        raise CalibrationError(
            f"no sphere found for {count - len(passing)} of the {count} spheres asked for (found {len(passing)}); "
            "give them with --sphere CX CY R")
    if len(passing) > count and passing[count].score >= EQUALLY_LIKELY * passing[count - 1].score:
        alike = ", ".join(f"({e.disc.cx:.0f}, {e.disc.cy:.0f}) r={e.disc.r:.0f}"
                          for e in sorted(passing[: count + 1], key=lambda e: (e.disc.cx, e.disc.cy)))
        raise CalibrationError(
            f"several equally likely spheres for --count {count}: {alike} carry highlights alike; "
            "give the one(s) to use with --sphere CX CY R")
    return passing[:count]


def _by_shape(image, *, count, min_radius, max_radius, rim_image) -> SphereSearch:
    """The largest round dark discs of one image, refined at the rim (no highlight evidence)."""
    discs = sorted(dark_discs(image, min_radius=min_radius, max_radius=max_radius),
                   key=lambda d: -d.roundness * d.r)
    want = 1 if count is None else count
    if len(discs) < want:
        raise CalibrationError(f"no sphere found: {len(discs)} dark round discs in the image, {want} asked for; "
                               "give it with --sphere CX CY R")
    rim = image if rim_image is None else rim_image
    spheres = sorted((refine_sphere(rim, d.cx, d.cy, d.r) for d in discs[:want]), key=lambda s: (s.cx, s.cy))
    return SphereSearch(spheres, [], "one image: the largest round dark disc(s), no highlight evidence")


def find_spheres(stack: np.ndarray, **options) -> list[Sphere]:
    """The spheres of :func:`search_spheres` (same options), sorted by column then row."""
    return search_spheres(stack, **options).spheres
