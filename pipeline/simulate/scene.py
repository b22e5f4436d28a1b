"""Scene descriptions for the simulator: a pydantic model read from TOML or JSON.

A scene names a surface, its materials, the lights, and the effects to render. Every effect is
off unless the scene names it (``[effects.noise]``, ``effects.shadows = true``...); an effect that is
off costs no time. The format is documented in ``docs/SCENES.md``; the presets are TOML files in
``pipeline/simulate/presets/``.

Units: lengths in pixels of the rendered image; ``size`` is ``[height, width]``; image positions
are ``(cx, cy) = (col, row)``, pixel centres at integer coordinates.
"""

from __future__ import annotations

import copy
import json
import tomllib
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Literal, Union

from pydantic import Field, ValidationError, field_validator, model_validator

from pipeline.errors import FormatError
from pipeline.simulate.effect_specs import Effects, SpecModel

__all__ = [
    "Scene",
    "load_scene",
    "list_presets",
    "deep_merge",
]

RGB = tuple[float, float, float]


def _rgb(value: Any) -> Any:
    """Accept one number for a grey colour."""
    if isinstance(value, (int, float)):
        return (float(value),) * 3
    return value


class MaterialSpec(SpecModel):
    """Lambertian albedo plus a Blinn-Phong lobe ``ks (n . h)^exponent`` (coloured for metals)."""

    albedo: RGB
    ks: RGB = (0.0, 0.0, 0.0)
    exponent: float = Field(50.0, gt=0)
    palette: list[RGB] | None = Field(None, description="per-tessera/per-object albedo choices")
    jitter: float = Field(0.0, ge=0, le=0.5, description="relative per-object albedo variation")

    @field_validator("albedo", "ks", mode="before")
    @classmethod
    def _grey(cls, v: Any) -> Any:
        return _rgb(v)

    @field_validator("albedo", "ks")
    @classmethod
    def _unit_range(cls, v: RGB) -> RGB:
        if any(not 0.0 <= c <= 2.0 for c in v):
            raise ValueError(f"each component must be in [0, 2], got {list(v)}")
        return v


# --- surfaces --------------------------------------------------------------------------------

class _Tesserae(SpecModel):
    """What the surfaces of tesserae in grout share: their tilts, their relief, their materials."""

    tilt_deg: float = Field(6.0, ge=0, le=45, description="std of the tessera tilt, degrees")
    relief: float = Field(2.0, ge=0, description="height of a tessera above the grout, pixels")
    mix: dict[str, float] = Field(default_factory=lambda: {"stone": 0.6, "glass": 0.25, "gold": 0.15})


class MosaicSurface(_Tesserae):
    """Tesserae (jittered Voronoi cells) with small random tilts, set proud of recessed grout."""

    kind: Literal["mosaic"]
    tessera_size: float = Field(14.0, ge=3, description="mean spacing of tesserae, pixels")
    grout: float = Field(1.5, ge=0, description="grout line width, pixels")


class DiscsSurface(_Tesserae):
    """Round tesserae (flat, tilted discs) set in grout; some near-black, as calibration distractors."""

    kind: Literal["discs"]
    radius: tuple[float, float] = Field((4.0, 9.0), description="min, max radius of a tessera, pixels")
    gap: float = Field(1.5, ge=0.5, description="smallest grout between two tesserae, pixels")
    dark_fraction: float = Field(0.15, ge=0, le=1, description="share of near-black tesserae")
    dark_radius: tuple[float, float] = Field((8.0, 16.0), description="min, max radius of a near-black tessera")
    dark_material: str = Field("black-glass", description="their material (the library's near-black glass)")

    @model_validator(mode="after")
    def _ranges(self) -> "DiscsSurface":
        for key in ("radius", "dark_radius"):
            lo, hi = getattr(self, key)
            if not 1.0 <= lo <= hi:
                raise ValueError(f"{key} must satisfy 1 <= min <= max, got {[lo, hi]}")
        return self


class LeafSurface(SpecModel):
    """A leaf (ellipse, midrib and veins in relief) lying on paper."""

    kind: Literal["leaf"]
    bulge: float = Field(4.0, ge=0, description="height of the leaf's centre, pixels")
    vein_height: float = Field(1.0, ge=0, description="height of the veins, pixels")
    veins: int = Field(7, ge=0, description="pairs of side veins")
    background: str = "paper"


class CoinsSurface(SpecModel):
    """Coins (raised discs with rim and relief) lying on paper."""

    kind: Literal["coins"]
    count: int = Field(5, ge=1, le=50)
    radius: tuple[float, float] = Field((0.10, 0.18), description="min, max radius / min(H, W)")
    thickness: float = Field(3.0, ge=0, description="coin height above the paper, pixels")
    relief: float = Field(1.0, ge=0, description="height of the relief on a coin's face, pixels")
    metals: list[str] = Field(default_factory=lambda: ["silver", "bronze", "gold"])
    background: str = "paper"


class ChartSurface(SpecModel):
    """A flat colour chart: a grid of matte patches on a black card."""

    kind: Literal["chart"]
    rows: int = Field(4, ge=1)
    cols: int = Field(6, ge=1)
    border: float = Field(0.08, ge=0, lt=0.5, description="gap between patches / patch pitch")


class FlatSurface(SpecModel):
    """One flat material over the whole image (for isolating effects)."""

    kind: Literal["flat"]
    material: str = "white"


Surface = Annotated[
    Union[MosaicSurface, DiscsSurface, LeafSurface, CoinsSurface, ChartSurface, FlatSurface],
    Field(discriminator="kind"),
]


# --- lights ------------------------------------------------------------------------------------

DOMES = ("broncolor-48", "poly-58", "flash-18")


class LightsSpec(SpecModel):
    """Where the lights are: a dome preset, a free-hand cluster, or an explicit list."""

    kind: Literal["dome", "free-hand", "list"] = "dome"
    dome: Literal["broncolor-48", "poly-58", "flash-18"] = "broncolor-48"
    count: int = Field(40, ge=1, le=500, description="free hand: number of lights")
    azimuth_deg: float | None = Field(None, description="free hand: centre of the cluster (random if unset)")
    spread_deg: float = Field(65.0, gt=0, le=180, description="free hand: half-width of the azimuth sector")
    elevation_deg: tuple[float, float] = Field((20.0, 70.0), description="free hand: elevation range")
    directions: list[tuple[float, float, float]] | None = Field(None, description="list: unit vectors")

    @model_validator(mode="after")
    def _check(self) -> "LightsSpec":
        lo, hi = self.elevation_deg
        if not 0.0 < lo <= hi < 90.0:
            raise ValueError(f"elevation_deg must satisfy 0 < min <= max < 90, got {[lo, hi]}")
        if self.kind == "list" and not self.directions:
            raise ValueError("kind = 'list' needs 'directions' (a list of [lu, lv, lw])")
        return self


# --- scene elements ----------------------------------------------------------------------------

class CameraSpec(SpecModel):
    """A pinhole camera at height ``focal_length_px`` above the image centre (perspective).

    Without ``[camera]`` the camera is orthographic (viewer ``(0, 0, 1)`` everywhere). With it, the
    surface plane z = 0 is imaged at one pixel per pixel unit, the viewer direction varies per pixel,
    ``normalize(-X, -Y, f - height)``, and spheres are ray traced (an off-centre sphere images as an
    ellipse). The parallax of the relief itself (``X h / f``, a small fraction of a pixel) is ignored.
    """

    focal_length_px: float = Field(gt=0)


class SphereSpec(SpecModel):
    """A black glossy calibration sphere, centre in the surface plane (z = 0)."""

    cx: float
    cy: float
    r: float = Field(gt=2)
    albedo: float = Field(0.01, ge=0, le=1)
    ks: float = Field(0.9, ge=0, le=2)
    exponent: float = Field(2000.0, gt=0)
    partly_outside: bool = Field(False, description="allow the disc past the frame (its centre stays inside)")


class WhitePatchSpec(SpecModel):
    """A flat matte white reference patch ``[x, y, w, h]`` (pixels)."""

    region: tuple[int, int, int, int]
    albedo: float = Field(0.9, gt=0, le=1)


class CampaignSpec(SpecModel):
    """One large scene cut into overlapping tiles, each its own capture set with its own lights."""

    tiles: tuple[int, int] = Field((3, 3), description="rows, cols")
    tile_size: tuple[int, int] = Field((256, 256), description="height, width of a tile")
    overlap: float = Field(0.25, ge=0.05, le=0.75)
    sphere_radius: float = Field(18.0, ge=0, description="a sphere in every tile (0: none)")
    exposure_spread: float = Field(0.0, ge=0, le=0.3, description="per-tile gain in [1-s, 1+s]")
    rotations: dict[str, float] = Field(default_factory=dict, description="tile name -> degrees (ccw)")
    position_error: float = Field(0.0, ge=0, description="std of the error in campaign.json positions")
    write_rotation_hints: bool = True

    @field_validator("tiles", "tile_size")
    @classmethod
    def _positive(cls, v):
        if min(v) < 1:
            raise ValueError(f"must be positive, got {list(v)}")
        return v


class Scene(SpecModel):
    """A whole scene. See ``docs/SCENES.md``."""

    name: str = "scene"
    description: str = ""
    size: tuple[int, int] = Field((256, 256), description="height, width in pixels")
    channels: Literal[1, 3] = 3
    seed: int = 0
    encoding: Literal["linear", "srgb"] = "linear"
    bit_depth: Literal[8, 16] = 16
    format: Literal["tiff", "png", "jpeg"] = "tiff"
    exposure: float | Literal["auto"] = "auto"
    surface: Surface
    materials: dict[str, MaterialSpec] = Field(default_factory=dict)
    lights: LightsSpec = Field(default_factory=LightsSpec)
    effects: Effects = Field(default_factory=Effects)
    spheres: list[SphereSpec] = Field(default_factory=list)
    white_patch: WhitePatchSpec | None = None
    camera: CameraSpec | None = None
    campaign: CampaignSpec | None = None
    notes: str = ""

    @field_validator("size")
    @classmethod
    def _size(cls, v):
        if not (8 <= v[0] <= 16384 and 8 <= v[1] <= 16384):
            raise ValueError(f"height and width must be in [8, 16384], got {list(v)}")
        return v

    @field_validator("exposure")
    @classmethod
    def _exposure(cls, v):
        if v != "auto" and not v > 0:
            raise ValueError(f"must be 'auto' or a positive number of DN per unit radiance, got {v}")
        return v

    @model_validator(mode="after")
    def _inside(self) -> "Scene":
        if self.format == "jpeg" and self.bit_depth != 8:
            raise ValueError("format = 'jpeg' holds 8-bit images only; set bit_depth = 8 or use tiff/png")
        if self.camera is not None:
            for k, s in enumerate(self.spheres):
                if self.camera.focal_length_px <= 4 * s.r:
                    raise ValueError(f"camera.focal_length_px = {self.camera.focal_length_px} must exceed "
                                     f"4 x the radius of spheres[{k}] ({s.r})")
        if self.campaign is not None:
            return self
        h, w = self.size
        if self.effects.jpeg is not None and self.bit_depth != 8:
            raise ValueError("effects.jpeg compresses 8-bit images; set bit_depth = 8")
        for k, s in enumerate(self.spheres):
            if s.partly_outside and not (0 <= s.cx <= w - 1 and 0 <= s.cy <= h - 1):
                raise ValueError(f"spheres[{k}] (cx={s.cx}, cy={s.cy}): partly_outside keeps the centre in the "
                                 f"{w}x{h} image; move it")
            if not s.partly_outside and not (s.r <= s.cx <= w - 1 - s.r and s.r <= s.cy <= h - 1 - s.r):
                raise ValueError(
                    f"spheres[{k}] (cx={s.cx}, cy={s.cy}, r={s.r}) does not fit in the {w}x{h} image; "
                    "move it or make it smaller")
        if self.white_patch is not None:
            x, y, pw, ph = self.white_patch.region
            if pw <= 0 or ph <= 0 or x < 0 or y < 0 or x + pw > w or y + ph > h:
                raise ValueError(
                    f"white_patch.region {[x, y, pw, ph]} is not inside the {w}x{h} image")
        return self


# --- loading -----------------------------------------------------------------------------------

def deep_merge(base: dict, overrides: dict) -> dict:
    """Return ``base`` with ``overrides`` merged in: tables merge recursively, other values replace.

    A table whose ``kind`` changes (``{"surface": {"kind": "leaf"}}`` over a mosaic) replaces the
    old table instead of merging into it.
    """
    out = copy.deepcopy(base)
    for key, value in overrides.items():
        old = out.get(key)
        if (isinstance(value, dict) and isinstance(old, dict) and "kind" in value and "kind" in old
                and value["kind"] != old["kind"]):
            out[key] = copy.deepcopy(value)  # another kind of surface: its keys start afresh
        elif isinstance(value, dict) and isinstance(old, dict):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def _presets_dir():
    return resources.files("pipeline.simulate").joinpath("presets")


def list_presets() -> list[str]:
    """Names of the scene presets shipped with the package."""
    return sorted(p.name[: -len(".toml")] for p in _presets_dir().iterdir() if p.name.endswith(".toml"))


def _parse(text: str, source: str, suffix: str) -> dict:
    try:
        if suffix == ".json":
            data = json.loads(text)
        else:
            data = tomllib.loads(text)
    except json.JSONDecodeError as exc:
        raise FormatError(f"{source}:{exc.lineno}: not valid JSON ({exc.msg}); fix the scene file") from None
    except tomllib.TOMLDecodeError as exc:
        raise FormatError(f"{source}: not valid TOML ({exc}); fix the scene file") from None
    if not isinstance(data, dict):
        raise FormatError(f"{source}: a scene must be a table/object at the top level")
    return data


def _read_source(name_or_path: str | Path) -> tuple[dict, str]:
    text = str(name_or_path)
    path = Path(text)
    if path.suffix.lower() in (".toml", ".json") or path.exists():
        if not path.is_file():
            raise FormatError(f"{path}: scene file not found; give a preset name ({', '.join(list_presets())}) "
                              "or the path of a .toml/.json scene")
        return _parse(path.read_text(encoding="utf-8"), str(path), path.suffix.lower()), str(path)
    preset = _presets_dir().joinpath(f"{text}.toml")
    if not preset.is_file():
        raise FormatError(f"unknown scene {text!r}; presets: {', '.join(list_presets())}, "
                          "or give the path of a .toml/.json scene")
    return _parse(preset.read_text(encoding="utf-8"), f"preset {text}", ".toml"), f"preset {text}"


_SURFACE_KINDS = ("mosaic", "discs", "leaf", "coins", "chart", "flat")


def scene_from_dict(data: dict, source: str = "scene") -> Scene:
    """Validate a scene given as a dict; errors become one :class:`FormatError` line per problem."""
    try:
        return Scene.model_validate(data)
    except ValidationError as exc:
        lines = []
        for err in exc.errors():
            parts = [str(p) for p in err["loc"]]
            if len(parts) > 1 and parts[0] == "surface" and parts[1] in _SURFACE_KINDS:
                del parts[1]  # the discriminator's tag, not a key the user wrote
            loc = ".".join(parts) or "(top)"
            msg = err["msg"].removeprefix("Value error, ")
            if err["type"] == "extra_forbidden":
                msg = "unknown key; see docs/SCENES.md for the keys of this table"
            elif err["type"] == "model_type" and len(parts) == 2 and parts[0] == "effects":
                msg = "an effect is true, false or a table of its parameters (see docs/SCENES.md)"
            lines.append(f"{source}: {loc}: {msg}")
        raise FormatError("\n".join(lines)) from None


def load_scene(name_or_path: str | Path, overrides: dict | None = None) -> Scene:
    """Load a preset by name or a scene file (``.toml`` or ``.json``), then deep-merge ``overrides``.

    Parameters
    ----------
    name_or_path : str or Path
        A preset name (see :func:`list_presets`) or the path of a scene file.
    overrides : dict, optional
        Merged into the scene before validation, so a test can shrink a preset:
        ``load_scene("mosaic", {"size": [64, 64]})``.

    Returns
    -------
    Scene

    Raises
    ------
    FormatError
        Unknown preset, unreadable file, or invalid values (one line per problem, naming the key).
    """
    if isinstance(name_or_path, Scene):
        data, source = name_or_path.model_dump(mode="python"), "scene"
    else:
        data, source = _read_source(name_or_path)
    if overrides:
        data = deep_merge(data, overrides)
    return scene_from_dict(data, source)
