"""``campaign.json``: the tiles of a campaign and their optional position and rotation hints.

The format is in docs/ARCHITECTURE.md (Campaigns). :func:`load_campaign` validates the file and
that every tile folder exists; :func:`capture_spheres` reads a tile's calibration spheres from its
capture's ``capture.json`` (the stitch leaves them out).
"""

from __future__ import annotations

import json
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from pipeline.errors import FormatError

__all__ = ["CAMPAIGN_JSON", "Campaign", "CampaignTile", "Publication", "capture_spheres", "load_campaign"]

CAMPAIGN_JSON = "campaign.json"


class CampaignTile(BaseModel):
    """One tile of ``campaign.json``."""

    model_config = ConfigDict(extra="allow")
    name: str
    path: str
    position: list[float] | None = Field(default=None, min_length=2, max_length=2)
    rotation: float | None = None


class Statement(BaseModel):
    """A IIIF ``requiredStatement``: what must be shown with the object (an attribution, a credit)."""

    label: str = "Attribution"
    value: str = Field(min_length=1)


class Provider(BaseModel):
    """The institution that provides the object (IIIF ``provider``)."""

    label: str = Field(min_length=1)
    homepage: str | None = Field(default=None, pattern=r"^https?://")


class Publication(BaseModel):
    """``iiif`` of ``campaign.json`` (or of a capture's ``capture.json``): what the IIIF manifest states
    about the object's use (docs/EXPORT.md)."""

    model_config = ConfigDict(extra="forbid")
    rights: str | None = Field(default=None, pattern=r"^https?://",
                               description="a Creative Commons or RightsStatements.org URL")
    required_statement: Statement | None = None
    provider: Provider | None = None


class Campaign(BaseModel):
    """``campaign.json`` (docs/ARCHITECTURE.md): name, capture type, tiles with optional hints, and the
    ``iiif`` publication metadata the export's manifest carries."""

    model_config = ConfigDict(extra="allow")
    name: str
    capture_type: str = "free-hand"
    tiles: list[CampaignTile] = Field(min_length=1)
    iiif: Publication | None = None


def load_campaign(campaign_dir: str | Path) -> tuple[Path, Campaign]:
    """Read and validate ``campaign.json``; every tile folder must exist.

    Returns
    -------
    (root, campaign) : the folder the tile paths are relative to, and the campaign.

    Raises
    ------
    FormatError
        Naming the file and the field (or the missing tile folder) and what to do.
    """
    root = Path(campaign_dir)
    path = root / CAMPAIGN_JSON if root.is_dir() else root
    if path.name != CAMPAIGN_JSON or not path.is_file():
        raise FormatError(f"{root}: no {CAMPAIGN_JSON} there; give a campaign folder (see docs/ARCHITECTURE.md)")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        line = getattr(exc, "lineno", None)
        where = f"{path}:{line}" if line else f"{path}"
        raise FormatError(f"{where}: not valid JSON ({exc}); fix the file") from None
    try:
        campaign = Campaign.model_validate(data)
    except ValidationError as exc:
        err = exc.errors()[0]
        loc = ".".join(str(p) for p in err["loc"])
        raise FormatError(f"{path}: field {loc!r}: {err['msg']}; fix campaign.json") from None
    names = [t.name for t in campaign.tiles]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise FormatError(f"{path}: tile names {dup} appear more than once; give each tile its own name")
    for t in campaign.tiles:
        if not (path.parent / t.path).is_dir():
            raise FormatError(f"{path}: tile {t.name!r}: folder {t.path!r} does not exist; fix its 'path'")
    return path.parent, campaign


def capture_spheres(source, *, margin: float = 1.2, pad: float = 3.0) -> list[tuple[float, float, float]]:
    """Discs (cx, cy, r) of the calibration spheres in the ``capture.json`` of the capture folder
    ``source`` (a result's ``source`` attr), enlarged by ``margin`` and ``pad`` pixels for the
    shadow and the rim; [] if there are none or ``source`` is not a folder with one."""
    if not isinstance(source, (str, Path)):
        return []
    path = Path(source) / "capture.json"
    try:
        spheres = json.loads(path.read_text(encoding="utf-8")).get("spheres") or []
    except (OSError, ValueError, AttributeError):
        return []
    discs = []
    for sph in spheres:
        try:
            discs.append((float(sph["cx"]), float(sph["cy"]), float(sph["r"]) * margin + pad))
        except (KeyError, TypeError, ValueError):
            continue
    return discs
