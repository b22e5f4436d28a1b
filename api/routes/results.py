"""Results (placeholder until the IIIF part lands)."""

from fastapi import APIRouter

router = APIRouter(prefix="/results", tags=["results"])
