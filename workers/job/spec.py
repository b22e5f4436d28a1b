"""A job description: what one job processes, where its result goes, with which options.

The service writes one for every attempt of a job (:meth:`api.storage.Storage.job_store` for a store),
and ``tessera job JOB.json`` reads one from a file::

    {"campaign": "capture",               // the campaign folder (campaign.json + a capture set per tile)
     "out": "jobs/j1/result",             // the result to write; the export goes beside it
     "params": {"fit": {"solver": "lts"}},// pipeline.options.CampaignOptions (defaults when absent)
     "export": true,                      // the static export (IIIF tiles, viewer) and its zip
     "store": {"url": "s3://bucket/prefix", "options": {}, "scratch": "/tmp"}}   // optional

Without ``store`` both paths are local (a relative one is taken from the description's folder);
with it they are URLs in that store, and the job's workers need no shared file system.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from pipeline.errors import FormatError, ParameterError
from pipeline.options import CampaignOptions
from storage.store import is_url

__all__ = ["DEFAULT_FUNCTION", "JobSpec", "JobStore", "load_job"]

#: what a job runs unless its description names another ``module:function`` of the same signature
DEFAULT_FUNCTION = "workers.campaign.run:run_campaign"


class JobStore(BaseModel):
    """The fsspec store a job's files live in."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    url: str = Field(description="fsspec URL of the store's root, such as s3://bucket/prefix.")
    options: dict[str, Any] = Field(default_factory=dict, description="fsspec options of the store.")
    scratch: str | None = Field(None, description="Local folder for the job's scratch copies (default: the "
                                                  "system's temporary folder).")
    retry_seconds: float | None = Field(None, gt=0, description="How long store calls are retried while the "
                                                                "store does not answer.")

    def mapping(self) -> dict[str, Any]:
        """The store as the store functions of :mod:`workers` take it (url, options, scratch...)."""
        return self.model_dump(exclude_none=True)


class JobSpec(BaseModel):
    """One job: its campaign, its result, its options (see the module docstring)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    campaign: str = Field(description="The campaign folder, or its URL in the store.")
    out: str = Field(description="The result to write, or its URL in the store; the export goes beside it.")
    params: CampaignOptions = Field(default_factory=CampaignOptions, description="The campaign's options.")
    export: bool = Field(True, description="Write the static export and its zip beside the result.")
    store: JobStore | None = Field(None, description="The store the files live in (none: local files).")
    function: str = Field(DEFAULT_FUNCTION, description="`module:function` with run_campaign's signature.")

    @model_validator(mode="after")
    def _paths_where_the_files_are(self) -> JobSpec:
        for name in ("campaign", "out"):
            if is_url(getattr(self, name)) != (self.store is not None):
                raise ValueError(f"{name} {getattr(self, name)!r}: " + (
                    "give its URL in the store" if self.store is not None else
                    "a URL needs the store it is in: give store (url, options)"))
        return self

    @property
    def in_store(self) -> bool:
        """A campaign job whose fits, stitch and export are tasks on the store (no staging)."""
        return self.store is not None and self.function == DEFAULT_FUNCTION


def _explain(path: Path, exc: ValidationError) -> str:
    """One line per problem: the file, the field and the value given, what is wrong."""
    lines = []
    for err in exc.errors():
        shown = err.get("input")
        value = f" {shown!r}" if err["loc"] and isinstance(shown, (str, int, float, bool)) else ""
        where = ".".join(map(str, err["loc"]))
        lines.append(f"{path}: {where + value + ': ' if where else ''}{err['msg'].removeprefix('Value error, ')}")
    return "\n".join(lines)


def load_job(path: str | Path) -> JobSpec:
    """The job description in the JSON file ``path``; relative local paths are taken from its folder.

    Raises :class:`ParameterError` (no such file, a bad field: one line each, naming the field) or
    :class:`FormatError` (not JSON)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ParameterError(f"job description {path}: cannot be read ({exc.strerror or exc}): give a JSON "
                             "file such as docs/ARCHITECTURE.md shows") from None
    try:
        doc = json.loads(text)
    except ValueError as exc:
        raise FormatError(f"{path}: not JSON ({exc}): fix the job description") from None
    if not isinstance(doc, dict):
        raise FormatError(f"{path}: a job description is a JSON object, not {type(doc).__name__}")
    try:
        spec = JobSpec.model_validate(doc)
    except ValidationError as exc:
        raise ParameterError(_explain(path, exc)) from None
    if spec.store is not None:
        return spec
    root = path.resolve().parent
    local = {k: str(root / v) for k in ("campaign", "out") if not is_url(v := getattr(spec, k))}
    return spec.model_copy(update=local)
