"""Campaigns and their tiles (each tile is one capture set: one camera position, many lights)."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException
from sqlalchemy import func, select

from api import crud, models
from api.deps import CurrentInstitution, Limit, SessionDep, SettingsDep, Skip, StorageDep
from api.schemas.campaigns import (
    CampaignCreate,
    CampaignPublic,
    CampaignUpdate,
    CampaignsPublic,
    TileCreate,
    TilePublic,
    TilesPublic,
)

router = APIRouter(prefix="/campaigns", tags=["campaigns"])


def tile_public(tile: models.Tile) -> TilePublic:
    out = TilePublic.model_validate(tile)
    out.file_count = len(tile.files)
    out.total_bytes = sum(f.size for f in tile.files)
    return out


def campaign_public(campaign: models.Campaign) -> CampaignPublic:
    out = CampaignPublic.model_validate(campaign, from_attributes=True)
    out.tiles = [tile_public(t) for t in campaign.tiles]
    return out


@router.post("", status_code=201, response_model=CampaignPublic)
def create_campaign(body: CampaignCreate, institution: CurrentInstitution, session: SessionDep,
                    settings: SettingsDep) -> CampaignPublic:
    """A campaign with its tiles (at most ``max_campaigns`` per institution: 403 beyond)."""
    crud.lock_institution(session, institution.id)
    have = session.scalar(select(func.count()).select_from(models.Campaign)
                          .where(models.Campaign.institution_id == institution.id))
    if have >= settings.max_campaigns:
        raise HTTPException(403, detail=f"quota: the institution has {have} campaigns, the limit is "
                                        f"{settings.max_campaigns} (max_campaigns): delete one first")
    names = [t.name for t in body.tiles]
    if len(names) > settings.max_tiles_per_campaign:
        raise HTTPException(413, detail=f"{len(names)} tiles, more than the limit of {settings.max_tiles_per_campaign} "
                                        "per campaign (max_tiles_per_campaign): split the campaign")
    if len(set(names)) != len(names):
        raise HTTPException(422, detail="tile names must be unique within a campaign")
    campaign = models.Campaign(institution_id=institution.id, name=body.name, capture_type=body.capture_type,
                               iiif=body.iiif.model_dump(exclude_none=True) if body.iiif else None)
    campaign.tiles = [
        models.Tile(name=t.name, position=list(t.position) if t.position else None, rotation=t.rotation)
        for t in body.tiles
    ]
    session.add(campaign)
    session.commit()
    return campaign_public(campaign)


@router.get("", response_model=CampaignsPublic)
def list_campaigns(institution: CurrentInstitution, session: SessionDep, skip: Skip = 0,
                   limit: Limit = 100) -> CampaignsPublic:
    rows = session.scalars(
        select(models.Campaign).where(models.Campaign.institution_id == institution.id)
        .order_by(models.Campaign.created_at).offset(skip).limit(limit)
    ).all()
    return CampaignsPublic(data=[campaign_public(c) for c in rows], count=len(rows))


@router.get("/{campaign_id}", response_model=CampaignPublic)
def read_campaign(campaign_id: str, institution: CurrentInstitution, session: SessionDep) -> CampaignPublic:
    return campaign_public(crud.get_campaign(session, institution, campaign_id))


@router.patch("/{campaign_id}", response_model=CampaignPublic)
def update_campaign(campaign_id: str, body: CampaignUpdate, institution: CurrentInstitution,
                    session: SessionDep) -> CampaignPublic:
    """Set (or clear, with ``null``) the campaign's IIIF publication metadata; the next job's export states it."""
    campaign = crud.get_campaign(session, institution, campaign_id)
    campaign.iiif = body.iiif.model_dump(exclude_none=True) if body.iiif else None
    session.commit()
    return campaign_public(campaign)


@router.delete("/{campaign_id}", status_code=204)
def delete_campaign(campaign_id: str, institution: CurrentInstitution, session: SessionDep,
                    storage: StorageDep) -> None:
    """Delete a campaign with its files, jobs and results (409 while a job runs)."""
    campaign = crud.get_campaign(session, institution, campaign_id)
    crud.refuse_if_busy(session, campaign)
    for job in session.scalars(select(models.Job).where(models.Job.campaign_id == campaign.id)):
        session.delete(job)
    for tile in campaign.tiles:
        for up in session.scalars(select(models.Upload).where(models.Upload.tile_id == tile.id)):
            storage.upload_part(up.id).unlink(missing_ok=True)
            session.delete(up)
    session.delete(campaign)
    session.commit()
    storage.remove_tree(storage.campaign_dir(institution.id, campaign.id))


@router.post("/{campaign_id}/tiles", status_code=201, response_model=TilePublic)
def create_tile(campaign_id: str, body: TileCreate, institution: CurrentInstitution,
                session: SessionDep, settings: SettingsDep) -> TilePublic:
    campaign = crud.get_campaign(session, institution, campaign_id)
    crud.lock_institution(session, institution.id)
    crud.refuse_if_busy(session, campaign)
    have = session.scalar(select(func.count()).select_from(models.Tile).where(models.Tile.campaign_id == campaign.id))
    if have >= settings.max_tiles_per_campaign:
        raise HTTPException(403, detail=f"quota: campaign {campaign.id} has {have} tiles, the limit is "
                                        f"{settings.max_tiles_per_campaign} (max_tiles_per_campaign)")
    if any(t.name == body.name for t in campaign.tiles):
        raise HTTPException(409, detail=f"tile {body.name!r} exists already in campaign {campaign.id}")
    tile = models.Tile(campaign_id=campaign.id, name=body.name,
                       position=list(body.position) if body.position else None, rotation=body.rotation)
    session.add(tile)
    session.commit()
    session.refresh(tile)
    return tile_public(tile)


@router.get("/{campaign_id}/tiles", response_model=TilesPublic)
def list_tiles(campaign_id: str, institution: CurrentInstitution, session: SessionDep) -> TilesPublic:
    campaign = crud.get_campaign(session, institution, campaign_id)
    return TilesPublic(data=[tile_public(t) for t in campaign.tiles], count=len(campaign.tiles))


@router.get("/{campaign_id}/tiles/{tile}", response_model=TilePublic)
def read_tile(campaign_id: str, tile: str, institution: CurrentInstitution, session: SessionDep) -> TilePublic:
    campaign = crud.get_campaign(session, institution, campaign_id)
    return tile_public(crud.get_tile(session, campaign, tile))


@router.delete("/{campaign_id}/tiles/{tile}", status_code=204)
def delete_tile(campaign_id: str, tile: str, institution: CurrentInstitution, session: SessionDep,
                storage: StorageDep) -> None:
    campaign = crud.get_campaign(session, institution, campaign_id)
    crud.refuse_if_busy(session, campaign)
    row = crud.get_tile(session, campaign, tile)
    for up in session.scalars(select(models.Upload).where(models.Upload.tile_id == row.id)):
        storage.upload_part(up.id).unlink(missing_ok=True)
        session.delete(up)
    session.delete(row)
    session.commit()
    storage.remove_tree(storage.tile_dir(institution.id, campaign.id, row.name))
