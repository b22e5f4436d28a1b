"""Every option a request can carry, as pydantic models: validated once, where the request enters.

The command line (:mod:`workers.cli`) declares its flags from these models (default, help text and
valid choices come from here) and the service takes :class:`CampaignOptions` as a job's ``params``
(a bad option is a 422 naming its field path; the OpenAPI schema lists every option). Kernels and
workers receive validated instances and check array shapes only.

Valid choices come from the registries: :data:`pipeline.bases.BASES` (a basis registered there is a
valid ``basis`` at once), :data:`pipeline.solvers.SOLVERS`, :data:`pipeline.cuts.METHODS`,
:data:`pipeline.io.raw.DEMOSAICS`.
Messages do not repeat the value or the field's name: the caller's error handler adds the name the
user knows (a flag on the command line, the field path in the service).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Annotated, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, ValidationInfo, field_validator

from pipeline import cuts
from pipeline.bases import BASES
from pipeline.io.raw import DEFAULT_DEMOSAIC, DEMOSAICS
from pipeline.solvers import FLOAT_DTYPES, SOLVERS, Conditioning, LTSOptions

__all__ = ["CampaignOptions", "ExportOptions", "FitOptions", "QualityOptions", "StitchOptions", "choices", "basis_names",
           "solver_names"]


def basis_names() -> list[str]:
    """The bases a fit may use: every one registered in :data:`pipeline.bases.BASES`."""
    return sorted(BASES)


def solver_names() -> list[str]:
    """The solvers a fit may use (:data:`pipeline.solvers.SOLVERS`, in their documented order)."""
    return list(SOLVERS)


def _one_of(names: Callable[[], Iterable[str]], what: str):
    """A validator accepting a name of ``names()`` (read when validating, so registrations count)."""

    def check(value: str) -> str:
        known = list(names())
        if value not in known:
            raise ValueError(f"not a known {what}; use one of {', '.join(known)}")
        return value

    return AfterValidator(check)


def _enum_of(names: Callable[[], Iterable[str]]):
    """JSON-schema ``enum`` filled when the schema is made (after every registration)."""

    def extra(schema: dict) -> None:
        schema["enum"] = list(names())

    return extra


Basis = Annotated[str, _one_of(basis_names, "basis")]
Solver = Annotated[str, _one_of(solver_names, "solver")]
ThresholdMethod = Annotated[str, _one_of(lambda: cuts.METHODS, "threshold method")]
Demosaic = Annotated[str, _one_of(lambda: DEMOSAICS, "demosaic")]


def choices(model: type[BaseModel], field: str) -> list[str]:
    """The valid values of a field with a fixed set of choices (as the JSON schema lists them)."""
    schema = model.model_json_schema()["properties"][field]
    for part in [schema, *schema.get("anyOf", [])]:
        if "enum" in part:
            return list(part["enum"])
        if "const" in part:
            return [part["const"]]
    raise KeyError(f"{model.__name__}.{field} has no fixed choices")


class _Options(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    def to_dict(self) -> dict:
        """A JSON-able dict of every option (tuples as lists)."""
        return self.model_dump(mode="json")

    @classmethod
    def from_dict(cls, d: dict):
        """Options from :meth:`to_dict` output (or a request); unknown keys are refused by name."""
        return cls.model_validate(d)

    def replace(self, **changes):
        """A copy with some options changed (validated again)."""
        return type(self).model_validate({**self.model_dump(), **changes})

    def __dask_tokenize__(self):
        return (type(self).__name__, self.model_dump_json())


class FitOptions(_Options):
    """Every option of the per-pixel fit (:func:`pipeline.fit.fit_block`); recorded in the result's
    ``params`` attr."""

    basis: Basis = Field("ptm", description="Matte basis of the per-pixel fit.",
                         json_schema_extra=_enum_of(basis_names))
    solver: Solver = Field("qr", description="Least-squares solver: necf (normal equations), qr, svd, or lts "
                           "(least trimmed squares, robust to shadows and highlights).",
                           json_schema_extra=_enum_of(solver_names))
    dtype: Literal["float32", "float64"] = Field(
        "float32", description="Working precision of the fit (layers are stored float32 either way).")
    gamma: float = Field(0.7, gt=0, le=1, description="Glossy pixels take their colour from the image with L "
                         "nearest gamma * max L (the thesis uses 0.7).")
    shadow_floor: float = Field(
        0.0, ge=0, lt=1, description="Samples with L below it are shadowed (masked from the fit, photometric "
        "stereo and gloss); 0 = off. On the simulated mosaic with cast shadows a floor of 0.01 lowered the "
        "held-out matte PSNR from 32.40 to 31.97 dB.")
    saturation_ceiling: float = Field(
        0.995, gt=0, le=1, description="Samples with a channel at or above this fraction of the full range are "
        "saturated (masked from the fit and photometric stereo, kept for gloss).")
    full_range: float | None = Field(None, gt=0, le=1e12, allow_inf_nan=False, description="Full scale of the input "
                                     "values; none: the integer dtype's maximum, 1.0 for floats.")
    min_valid: int | None = Field(None, ge=1, le=100_000, description="Fewest valid samples a pixel's own masked fit needs; "
                                  "none: the basis size K.")
    n_classes: int = Field(3, ge=1, le=255, description="Number of material classes cut from the MV histogram "
                           "(one more than the thresholds, when they are given).")
    thresholds: tuple[Annotated[float, Field(allow_inf_nan=False)], ...] | None = Field(
        None, max_length=254, description="MV cuts (increasing, inside (0, 1)) instead of automatic ones, e.g. "
        "[0.15, 0.44]; n_classes - 1 of them.")
    threshold_method: ThresholdMethod = Field("otsu", description="How the automatic MV cuts are found.",
                                              json_schema_extra=_enum_of(lambda: cuts.METHODS))
    gloss_classes: tuple[Annotated[int, Field(ge=0, le=254)], ...] | None = Field(
        None, description="Classes that are glossy (colour by the gamma rule, gloss rendered); none: all.")
    gloss_detect: float = Field(0.1, ge=0, le=1e12, allow_inf_nan=False, description="A glossy-class pixel takes the "
                                "gamma-rule colour only where its brightest sample exceeds the matte fit by "
                                "more than this fraction of its value (gloss detected).")
    normals: Literal["ps", "ptm"] = Field("ps", description="Normals by photometric stereo (ps) or the PTM "
                                          "maximum (ptm; needs basis ptm).")
    encoding: Literal["srgb", "linear"] = Field("srgb", description="Encoding of the input values; the fit "
                                                "works on them as they are, photometric stereo decodes sRGB.")
    demosaic: Demosaic = Field(DEFAULT_DEMOSAIC, description="Camera raw input: the demosaic of the Bayer "
                               "samples: menon (directional, as accurate as LibRaw's AHD on the simulated dome "
                               "and 5x faster), OpenCV's bilinear or ea (edge-aware; faster, 0.7-5 dB less "
                               "accurate) or vng (8-bit; slower than menon, less accurate), or ahd (LibRaw's own "
                               "full development). BENCHMARKS.md raw.",
                               json_schema_extra=_enum_of(lambda: DEMOSAICS))
    centre: bool = Field(True, description="Centre the non-constant columns of the design matrix.")
    scale_columns: bool = Field(True, description="Scale the design matrix's columns to unit norm.")
    tikhonov: Annotated[float, Field(ge=0, le=1e12, allow_inf_nan=False)] | Literal["auto"] = Field(
        0.0, description="Ridge parameter relative to unit column norms (0: off), or 'auto'.")
    max_condition: float = Field(1e4, gt=1, le=1e16, allow_inf_nan=False,
                                 description="Target condition number of the regularised system (tikhonov 'auto').")
    rcond: float | None = Field(None, gt=0, lt=1, description="Relative singular-value cut-off; none: "
                                "max(N, K) * eps.")
    lts_fraction: float | None = Field(None, ge=0.5, le=1, description="lts: fraction of samples kept; none: "
                                       "(N + K + 1) / 2N.")
    lts_starts: int | None = Field(None, ge=0, le=500, description="lts: random elemental starts (at most 500: each costs\n                                   a fit per pixel); none: enough for 25% outliers at 99.9% (10 to 100).")
    lts_max_iter: int = Field(30, ge=1, le=200, description="lts: most C-steps per start.")
    lts_seed: int = Field(0, ge=0, le=2**63 - 1, description="lts: seed of the random starts.")

    @field_validator("thresholds")
    @classmethod
    def _thresholds(cls, value, info: ValidationInfo):
        if value is None:
            return value
        outside = [t for t in value if not 0 < t < 1]
        if outside:
            raise ValueError(f"{outside[0]:g} is outside (0, 1); the cuts are mean values (MV), which lie in [0, 1]")
        if any(b <= a for a, b in zip(value, value[1:])):
            raise ValueError("the MV cuts must be strictly increasing, e.g. [0.15, 0.44]")
        n = info.data.get("n_classes")
        if n is not None and n != len(value) + 1:
            raise ValueError(f"disagree with n_classes {n}: {len(value)} threshold(s) make {len(value) + 1} "
                             f"classes; give n_classes {len(value) + 1} or {n - 1} thresholds")
        return value

    @field_validator("normals")
    @classmethod
    def _normals(cls, value, info: ValidationInfo):
        basis = info.data.get("basis")
        if value == "ptm" and basis is not None and basis != "ptm":
            raise ValueError(f"'ptm' (the PTM maximum) needs basis ptm, not {basis!r}; use normals ps")
        return value

    # -- derived -----------------------------------------------------------------------------
    @property
    def float_dtype(self):
        return FLOAT_DTYPES[self.dtype]

    @property
    def conditioning(self) -> Conditioning:
        return Conditioning(scale=self.scale_columns, centre=self.centre, tikhonov=self.tikhonov,
                            max_condition=self.max_condition, rcond=self.rcond)

    @property
    def lts(self) -> LTSOptions:
        return LTSOptions(fraction=self.lts_fraction, starts=self.lts_starts, max_iter=self.lts_max_iter,
                          seed=self.lts_seed)

    @property
    def normals_method(self) -> str:
        """The result attr: ``photometric-stereo`` or ``ptm-maximum``."""
        return "photometric-stereo" if self.normals == "ps" else "ptm-maximum"


class StitchOptions(_Options):
    """Options of the stitch (every one is recorded in the result's ``stitch`` attr)."""

    chunk: int = Field(512, ge=16, le=8192, description="Output chunk and IIIF tile size (pixels).")
    sigma: float = Field(8.0, gt=0, le=256, description="High-pass sigma (pixels) of the registration layer.")
    min_overlap: int = Field(16, ge=1, le=65536, description="Smallest overlap (pixels both ways) of a joined pair.")
    max_residual: float = Field(1.0, gt=0, le=1e6, allow_inf_nan=False,
                                description="Pairs with a larger residual (pixels) in the global solve are dropped.")
    feather: float | None = Field(None, gt=0, le=65536, description="Cap of the feather weight (pixels); none: a ramp "
                                  "from each border to the tile's centre.")
    gains: bool = Field(True, description="Estimate per-tile gains from the overlaps (else 1).")
    max_levels: int | None = Field(None, ge=1, le=32, description="Cap on the pyramid levels.")
    cache_tiles: int = Field(4, ge=2, le=1024, description="Registration layers kept in memory at once.")
    mask_spheres: bool = Field(True, description="Leave each tile's calibration spheres out of the registration "
                               "and the gains, and let other tiles cover them in the blend.")
    max_shift: float | None = Field(None, gt=0, le=1e6, description="How far (pixels) a true shift may be from the "
                                    "campaign's hint; none: from the overlap.")


#: The basis of a campaign's tile fits when none is named (`tessera run`, the service's jobs).
CAMPAIGN_BASIS = "rbf"


class CampaignOptions(_Options):
    """Options of a campaign run (``tessera run``, a service job's ``params``)."""

    fit: FitOptions = Field(default_factory=lambda: FitOptions(basis=CAMPAIGN_BASIS),
                            description="Options of every tile's fit (default basis rbf: one learnt basis for the "
                            "whole campaign, BENCHMARKS realmosaic).")
    stitch: StitchOptions = Field(default_factory=StitchOptions, description="Options of the stitch.")
    calibrate_lights: bool = Field(True, description="Calibrate the lights of tiles with a sphere (else keep "
                                   "each tile's .lp).")
    keep_tiles: bool = Field(True, description="Keep the tile fits beside the result (an interrupted run "
                             "resumes from them).")
    fit_chunk: int = Field(512, ge=16, le=8192, description="Block size (pixels) of the tile fits: smaller "
                           "than a tile lets the cluster's workers share one tile.")
    relearn_basis: bool = Field(False, description="Learn the campaign's basis again from every tile (and fit "
                                "every tile again); else a stored one is kept and new tiles are projected on it.")


class ExportOptions(_Options):
    """Options of an export for viewers (``tessera export``)."""

    format: Literal["iiif", "relight", "ptm", "tiff16"] = Field(
        description="iiif (tiles + manifest + viewer), relight (OpenLIME), ptm (HP PTM 1.2 LRGB file), tiff16 "
        "(the thesis's 16-bit layers).")
    tile_size: int = Field(256, ge=16, le=4096, description="iiif: tile size in pixels.")
    base_url: str | None = Field(None, description="iiif: URL the folder will be served at (IIIF ids are absolute, "
                                 "under it); default http://127.0.0.1:8137/, where `tessera view OUT` serves it.")
    mask_spheres: bool = Field(False, description="iiif: treat a single capture's calibration spheres as no data "
                               "(transparent); a mosaic's uncovered spheres are already.")
    viewer: bool = Field(True, description="iiif: copy the WebGL viewer.")
    image_format: Literal["jpg", "png"] = Field("jpg", description="relight: jpg (relight's default) or png "
                                                "(lossless; OpenLIME's image layout reads plane_k.jpg only).")
    quality: int | None = Field(None, ge=1, le=100, description="JPEG quality of iiif colour tiles and relight planes "
                                "(default 95; 98 for the relight planes of an rbf result, whose 12 planes add "
                                "their JPEG errors).")


_GridEnd = Annotated[float, Field(ge=0, le=100, allow_inf_nan=False)]
Grid = tuple[_GridEnd, _GridEnd, Annotated[float, Field(ge=1e-3, le=100, allow_inf_nan=False)]]
"""(start, stop, step): at most 10^5 values."""


class QualityOptions(_Options):
    """The MSE_eRTI parameter search of the thesis (§5.3, ``tessera quality``)."""

    sweep: Literal["kd", "ks", "alpha"] = Field("kd", description="kd: MSE vs kd (PTM, eRTI ks=0, G2, G3); ks: kd "
                                                "then ks; alpha: ks per alpha.")
    alpha: float = Field(75.0, gt=0, le=1e4, allow_inf_nan=False, description="Shininess exponent held fixed (kd and ks "
                         "sweeps).")
    gloss: Literal["g2", "g3"] = Field("g2", description="Gloss model whose ks minimum is searched.")
    specular: Literal["phong", "blinn"] = Field("phong", description="Specular function (eq. 2.31 or 2.32).")
    ka: float = Field(0.0, ge=0, le=1e3, allow_inf_nan=False, description="Ambient coefficient held fixed.")
    ambient: float = Field(1.0, ge=0, le=1e3, allow_inf_nan=False, description="Ambient luminance La.")
    ks: float | None = Field(None, ge=0, le=1e3, allow_inf_nan=False, description="For sweep kd: ks of the gloss curves "
                             "(none: found by the procedure).")
    kd_grid: Grid = Field((0.0, 2.5, 0.05), description="kd values (start, stop, step).")
    ks_grid: Grid = Field((0.0, 3.0, 0.05), description="ks values (start, stop, step); a minimum at the end of "
                          "the grid is reported as such: widen it.")
    alphas: tuple[Annotated[float, Field(gt=0, le=1e4, allow_inf_nan=False)], ...] = Field(
        (50.0, 75.0, 100.0), min_length=1, max_length=1000, description="For sweep alpha: the alphas.")
    lights: tuple[Annotated[int, Field(ge=0, le=100_000)], ...] | None = Field(None, min_length=1, description="Capture lights "
                                                                   "to compare (none: all).")
    gloss_classes: tuple[Annotated[int, Field(ge=0, le=254)], ...] | None = Field(
        None, description="Classes that get gloss (none: the result's gloss_classes; all pixels if unset).")
    block_rows: int = Field(256, ge=1, le=65536, description="Rows of result layers read at a time for big results.")

    @field_validator("kd_grid", "ks_grid")
    @classmethod
    def _grid(cls, value):
        if value[1] < value[0]:
            raise ValueError(f"start {value[0]:g} is above stop {value[1]:g}")
        return value
