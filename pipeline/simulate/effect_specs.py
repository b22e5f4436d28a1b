"""The effects a scene names (``[effects.*]``), each a table of its parameters, and the base of
every scene table (:class:`SpecModel`: unknown keys are refused)."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field, field_validator


class SpecModel(BaseModel):
    """A table of a scene description: unknown keys are refused."""

    model_config = ConfigDict(extra="forbid", frozen=False)


class NoiseFx(SpecModel):
    """Sensor noise: Poisson shot noise (Gaussian approximation) plus Gaussian read noise."""

    full_well: float = Field(40000.0, gt=0, description="electrons at 65535 DN (sets the shot noise)")
    read: float = Field(4.0, ge=0, description="read noise std, DN")


class SaturationFx(SpecModel):
    """Overexpose and clip at the sensor's saturation level."""

    level: float = Field(1.0, gt=0, le=1, description="clip level / 65535")
    overexpose: float = Field(1.6, ge=1, description="exposure multiplier over the auto exposure")


class ShadowsFx(SpecModel):
    """Cast shadows from the height map (binary, marched along each light's direction)."""

    max_distance: float = Field(64.0, gt=0, description="longest shadow searched, pixels")


class AmbientFx(SpecModel):
    """A constant ambient light ``level * albedo`` added to every image."""

    level: float = Field(0.05, gt=0, le=1)


class LightSpreadFx(SpecModel):
    """Per-light intensity and colour differences (LEDs of one dome differ)."""

    intensity: float = Field(0.05, ge=0, le=0.5, description="std of log intensity")
    colour: float = Field(0.02, ge=0, le=0.3, description="std of per-channel gain")
    write_gains: bool = Field(False, description="write the corrections (1 / true gains) to capture.json light_gains")


class NearLightsFx(SpecModel):
    """Lights at a finite distance: per-pixel direction, inverse-square falloff."""

    distance: float = Field(1250.0, gt=0, description="light distance from the image centre, pixels")
    jitter: float = Field(0.0, ge=0, lt=0.5, description="relative spread of the distance")
    write_positions: bool = Field(True, description="write light_positions to capture.json")
    write_distance: bool = Field(False, description="write sphere_distance (the mean distance) to capture.json")


class VignettingFx(SpecModel):
    """Radial falloff ``1 - strength (r / r_corner)^2``."""

    strength: float = Field(0.3, gt=0, lt=1)


class DistortionFx(SpecModel):
    """Radial lens distortion ``x_d = x_u (1 + k1 r^2 + k2 r^4)``, r normalised by the half diagonal."""

    k1: float = Field(0.05, ge=-0.3, le=0.3)
    k2: float = Field(0.0, ge=-0.3, le=0.3)


class MisregistrationFx(SpecModel):
    """Sub-pixel translation of each image (camera creep between shots)."""

    std: float = Field(0.3, gt=0, le=5, description="std of the shift per axis, pixels")


class LightErrorFx(SpecModel):
    """Error in the light directions written to the ``.lp`` (rendering uses the true ones)."""

    std_deg: float = Field(1.0, gt=0, le=20)


class BloomFx(SpecModel):
    """Charge spilling from saturated pixels into their neighbours (before clipping)."""

    sigma: float = Field(1.5, gt=0, le=20, description="width of the spill (Gaussian std), pixels")
    strength: float = Field(0.3, gt=0, le=1, description="share of the light above saturation that spills")


class LampFx(SpecModel):
    """Lamps of finite size: each light is an elliptical patch of directions, not a point."""

    radius_deg: float = Field(1.5, gt=0, le=15, description="angular half-size across the lamp, degrees")
    elongation: float = Field(1.0, ge=1, le=8, description="length over width (long axis along the azimuth)")
    samples: int = Field(13, ge=3, le=200, description="point lights the patch is integrated with")


class JpegFx(SpecModel):
    """JPEG compression of each rendered 8-bit image (blocking, ringing), kept in the images."""

    quality: int = Field(90, ge=10, le=100)


def _named(value: Any) -> Any:
    if value is True:
        return {}
    if value is False:
        return None
    return value


class Effects(SpecModel):
    """The effects a scene names; each is ``None`` (off, not computed) unless named."""

    noise: NoiseFx | None = None
    saturation: SaturationFx | None = None
    shadows: ShadowsFx | None = None
    ambient: AmbientFx | None = None
    light_spread: LightSpreadFx | None = None
    near_lights: NearLightsFx | None = None
    vignetting: VignettingFx | None = None
    distortion: DistortionFx | None = None
    misregistration: MisregistrationFx | None = None
    light_error: LightErrorFx | None = None
    bloom: BloomFx | None = None
    lamp: LampFx | None = None
    jpeg: JpegFx | None = None

    @field_validator("*", mode="before")
    @classmethod
    def _on(cls, v: Any) -> Any:
        return _named(v)

    def named(self) -> list[str]:
        """Names of the effects that are on."""
        return [k for k in type(self).model_fields if getattr(self, k) is not None]
