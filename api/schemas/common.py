"""What the response models of the stored resources share."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict


class RowPublic(BaseModel):
    """A stored resource's first fields, read from its database row: its id and its name."""

    model_config = ConfigDict(from_attributes=True)
    id: str
    name: str
