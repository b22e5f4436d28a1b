"""A job's static export (IIIF level-0 tiles, manifest, ``erti.json``, viewer) and its zip, beside the result.

A local result is exported here (:func:`export_result`); a result in a store by tasks on the cluster
that read and write the store (:func:`export_stored_result`). Either way the export names its
sources as the campaign knows them (:func:`public_erti`, :func:`public_relight`), never a server path or
a store URL.
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

from pipeline.io.atomic import atomic_file
from pipeline.io.export_iiif import export_iiif
from pipeline.io.result import open_result
from workers.runtime.cluster import client_for
from workers.store.export import export_in_store

__all__ = ["campaign_name", "export_result", "export_stored_result", "public_erti", "public_relight"]


def campaign_name(campaign_dir: str | Path) -> str:
    """The campaign's name (its ``campaign.json``), else its folder's parent's (the campaign's id)."""
    try:
        return str(json.loads((Path(campaign_dir) / "campaign.json").read_text())["name"])
    except (OSError, ValueError, KeyError):
        return Path(campaign_dir).parent.name


def _campaign_relative(path: str) -> str:
    """A capture path as the tenant knows it: from the campaign's ``capture`` folder on (tile/...)."""
    parts = Path(path).parts
    if "capture" in parts:
        return "/".join(parts[len(parts) - parts[::-1].index("capture"):]) or "."
    return Path(path).name


def public_erti(doc: dict) -> dict:
    """An export's ``erti.json`` for the tenant: the result's sources (server paths, store URLs) cut
    to what is inside the campaign."""
    if isinstance(doc.get("source"), (str, list)):
        sources = doc["source"] if isinstance(doc["source"], list) else [doc["source"]]
        doc["source"] = [_campaign_relative(str(p)) for p in sources]
    return doc


def public_relight(doc: dict) -> dict:
    """An export's ``relight/info.json`` for the tenant: without the result's location (a server path or
    the store's URL) among tessera's entries."""
    if isinstance(doc.get("tessera"), dict):
        doc["tessera"].pop("source", None)
    return doc


def export_result(result: Path, folder: Path, *, title: str) -> Path:
    """The static export of the local ``result`` into ``folder`` (its ``erti.json`` and
    ``relight/info.json`` as :func:`public_erti` and :func:`public_relight` make them), and its zip
    beside it (``export.zip``)."""
    export_iiif(open_result(result), folder, overwrite=True, title=title, erti_hook=public_erti,
                relight_hook=public_relight)
    with atomic_file(folder.parent / "export.zip") as tmp:
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as zf:
            for path in sorted(folder.rglob("*")):
                if path.is_file():
                    zf.write(path, Path("export") / path.relative_to(folder))
    return folder


def export_stored_result(result_url: str, store: dict, scheduler: str | None, *, title: str,
                         progress=None) -> dict:
    """The static export of a result in the store, by tasks on the cluster, beside it in the store
    (``export/`` and ``export.zip``, where the service serves them from). Returns its timings."""
    parent = result_url.rstrip("/").rsplit("/", 1)[0]
    with client_for(scheduler, set_as_default=False, timeout="120s") as client:
        return export_in_store(result_url, f"{parent}/export", store, title=title, zip_url=f"{parent}/export.zip",
                               erti_hook=public_erti, relight_hook=public_relight, progress=progress,
                               client=client)
