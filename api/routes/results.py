"""Results of finished jobs: layers, the static export, a IIIF Image API server, the manifest, the viewer.

Everything here needs the institution's API key, except that a browser opening the viewer cannot
send headers: ``POST /results/{id}/viewer-token`` gives a short-lived link (HMAC-signed for that one
result); opening it sets a cookie scoped to the result's path so the viewer's own requests
(``erti.json``, tiles) pass too.
"""

from __future__ import annotations

import hashlib
import hmac
import io
import mimetypes
import posixpath
import time
from pathlib import Path
from typing import Annotated

import numpy as np
from fastapi import APIRouter, Depends, HTTPException, Query, Request, Response, Security
from fastapi.responses import FileResponse, JSONResponse, RedirectResponse
from sqlalchemy import select

from api import crud, models
from api.deps import SessionDep, SettingsDep, api_key_header, client_address, get_current_institution, public_base
from api.iiif import (
    IMAGE_CONTEXT,
    IIIFError,
    LayerRenderer,
    encode,
    finish,
    info_json,
    layer_views,
    parse_region,
    parse_size,
    rebase_export_json,
)
from api.limits import decimal
from api.schemas.results import LayerPublic, ResultPublic, ResultsPublic
from pipeline.errors import FormatError
from pipeline.io.export_manifest import publication_fields, publication_of
from pipeline.io.result import open_result, open_store_result
from storage.store import is_url, store_path

router = APIRouter(prefix="/results", tags=["results"])

MAX_LAYER_BYTES = 256 * 1024**2


def _sign(secret: bytes, job_id: str, key_id: str, expires: int) -> str:
    return hmac.new(secret, f"viewer:{job_id}:{key_id}:{expires}".encode(), hashlib.sha256).hexdigest()[:40]


def make_token(secret: bytes, job_id: str, key_id: str, seconds: int) -> tuple[str, int]:
    """A viewer token for one result, bound to the API key that asked for it: ``key_id.expires.signature``."""
    expires = int(time.time()) + seconds
    return f"{key_id}.{expires}.{_sign(secret, job_id, key_id, expires)}", expires


def check_token(secret: bytes, session, job: models.Job, token: str, max_seconds: int) -> bool:
    """The token is this result's, unexpired, and its key is still active in the job's institution."""
    if not token.isascii():
        return False
    key_id, _, rest = token.partition(".")
    expires, _, sig = rest.partition(".")
    now = time.time()
    if decimal(expires) is None or not now <= int(expires) <= now + max_seconds + 60:
        return False
    if not hmac.compare_digest(sig.encode(), _sign(secret, job.id, key_id, int(expires)).encode()):
        return False
    key = session.get(models.ApiKey, key_id)
    return key is not None and key.revoked_at is None and key.institution_id == job.institution_id


def _cookie(job_id: str) -> str:
    return f"tessera_viewer_{job_id}"


def _succeeded(job: models.Job) -> models.Job:
    if job.status != "succeeded" or not job.result_path:
        raise HTTPException(409, detail=f"job {job.id} is {job.status}: its result exists once it has succeeded")
    return job


def key_result_job(job_id: str, request: Request, session: SessionDep,
                   key: Annotated[str | None, Security(api_key_header)]) -> models.Job:
    """The finished job behind a result, by API key only (own jobs only)."""
    institution = get_current_institution(session, request, key)
    return _succeeded(crud.get_job(session, institution, job_id))


def result_job(job_id: str, request: Request, session: SessionDep, settings: SettingsDep,
               key: Annotated[str | None, Security(api_key_header)]) -> models.Job:
    """The finished job behind a result: by API key (own jobs only) or, for what the viewer and the IIIF
    clients read (viewer files, manifest, IIIF), by a viewer token of this result."""
    token = request.query_params.get("token") or request.cookies.get(_cookie(job_id))
    has_key = bool(key) or request.headers.get("authorization", "").lower().startswith("bearer ")
    if has_key or not token:
        job = key_result_job(job_id, request, session, key)
        request.state.holders = (f"key:{request.state.api_key_id}",)
        return job
    job = session.get(models.Job, job_id)
    if job is None or not check_token(request.app.state.secret, session, job, token, settings.viewer_token_seconds):
        request.app.state.lockout.fail(request.app.state.engine, client_address(request))
        raise HTTPException(401, detail="invalid or expired viewer token: ask for a new one with the API key "
                                        "(POST /results/{id}/viewer-token)")
    request.state.holders = (f"token:{token}", f"key:{token.partition('.')[0]}")  # its key's slots too
    return _succeeded(job)


ResultJob = Annotated[models.Job, Depends(result_job)]
KeyResultJob = Annotated[models.Job, Depends(key_result_job)]


def _result(request: Request, job: models.Job):
    if is_url(job.result_path):  # in the object store (TESSERA_STORAGE_URL): read through zarr's FsspecStore
        options = request.app.state.storage.options
        return request.app.state.renderers.get(("result", job.id),
                                               lambda: open_store_result(job.result_path, options))
    return request.app.state.renderers.get(("result", job.id), lambda: open_result(job.result_path))


def _views(request: Request, job: models.Job) -> dict:
    return request.app.state.renderers.get(("views", job.id),
                                           lambda: {v.id: v for v in layer_views(_result(request, job))})


def _renderer(request: Request, job: models.Job, layer: str) -> LayerRenderer:
    views = _views(request, job)
    if layer not in views:
        raise HTTPException(404, detail=f"layer {layer!r} not found in result {job.id} "
                                        f"(it has {', '.join(views)})")
    return request.app.state.renderers.get(("layer", job.id, layer),
                                           lambda: LayerRenderer(_result(request, job), views[layer]))


def _base(request: Request, settings, job_id: str) -> str:
    return f"{public_base(request)}{settings.api_prefix}/results/{job_id}"


def result_public(request: Request, settings, job: models.Job) -> ResultPublic:
    res = _result(request, job)
    base = _base(request, settings, job.id)
    layers = []
    for v in _views(request, job).values():
        arr = res.array(v.array)
        layers.append(LayerPublic(id=v.id, array=v.array, channels=list(v.channels), width=int(arr.shape[-1]),
                                  height=int(arr.shape[-2]), levels=res.levels(v.array), dtype=str(arr.dtype),
                                  info_url=f"{base}/iiif/{v.id}/info.json"))
    keep = ("basis", "terms", "solver", "encoding", "bit_depth", "luminance_scale", "thresholds", "flag_bits",
            "condition", "width", "height", "tessera_version")
    return ResultPublic(id=job.id, job_id=job.id, campaign_id=job.campaign_id, created_at=job.finished_at,
                        width=res.width, height=res.height, layers=layers,
                        attrs={k: res.attrs[k] for k in keep if k in res.attrs},
                        manifest_url=f"{base}/manifest.json", viewer_url=f"{base}/viewer/",
                        export_url=f"{base}/export")


@router.get("", response_model=ResultsPublic)
def list_results(request: Request, session: SessionDep, settings: SettingsDep,
                 institution: Annotated[models.Institution, Depends(get_current_institution)]) -> ResultsPublic:
    jobs = session.scalars(select(models.Job).where(models.Job.institution_id == institution.id,
                                                    models.Job.status == "succeeded")
                           .order_by(models.Job.finished_at)).all()
    data = []
    for job in jobs:
        try:
            data.append(result_public(request, settings, job))
        except Exception:  # a result removed from disk: leave it out of the list
            continue
    return ResultsPublic(data=data, count=len(data))


@router.get("/{job_id}", response_model=ResultPublic)
def read_result(job: KeyResultJob, request: Request, settings: SettingsDep) -> ResultPublic:
    return result_public(request, settings, job)


@router.get("/{job_id}/layers/{layer}")
def download_layer(job: KeyResultJob, layer: str, request: Request,
                   level: Annotated[int, Query(ge=0, le=64)] = 0) -> Response:
    """One layer (a result array, e.g. ``coefficients``) at one pyramid level, as a ``.npy`` file."""
    res = _result(request, job)
    if layer not in res.layers:
        raise HTTPException(404, detail=f"layer {layer!r} not found in result {job.id} (it has "
                                        f"{', '.join(res.layers)})")
    try:
        arr = res.array(layer, level)
    except FormatError as exc:
        raise HTTPException(404, detail=str(exc).split(": ", 1)[-1]) from None
    if arr.nbytes > MAX_LAYER_BYTES:
        raise HTTPException(413, detail=f"layer {layer!r} level {level} is {arr.nbytes} bytes: ask for a coarser "
                                        "level (?level=N) or use the IIIF endpoint")
    buf = io.BytesIO()
    np.save(buf, np.asarray(arr[...]), allow_pickle=False)
    return Response(buf.getvalue(), media_type="application/octet-stream",
                    headers={"Content-Disposition": f'attachment; filename="{layer}-{level}.npy"'})


def _export_dir(job: models.Job) -> Path:
    return Path(job.result_path).parent / "export"


@router.get("/{job_id}/export")
def download_export(job: KeyResultJob, request: Request) -> FileResponse:
    """The static export (IIIF level-0 tiles, manifest, erti.json, WebGL viewer) as one zip."""
    if is_url(job.result_path):
        return _store_file(request, job, "export.zip", media_type="application/zip",
                           filename=f"tessera-{job.id}.zip", what="static export")
    path = Path(job.result_path).parent / "export.zip"
    if not path.is_file():
        raise HTTPException(404, detail=f"result {job.id} has no static export (the job ran with export=false "
                                        "or the export failed: see the job's logs)")
    return FileResponse(path, media_type="application/zip", filename=f"tessera-{job.id}.zip")


@router.get("/{job_id}/manifest.json")
def manifest(job: ResultJob, request: Request, settings: SettingsDep) -> JSONResponse:
    """IIIF Presentation 3 manifest: one canvas, a Choice of every layer, each a live Image API 3 service."""
    res = _result(request, job)
    base = _base(request, settings, job.id)
    canvas = f"{base}/canvas/1"
    items = []
    for v in _views(request, job).values():
        r = _renderer(request, job, v.id)
        items.append({"id": f"{base}/iiif/{v.id}/full/max/0/default.{v.fmt}", "type": "Image",
                      "format": "image/jpeg" if v.fmt == "jpg" else "image/png",
                      "width": r.width, "height": r.height, "label": {"en": [v.id]},
                      "service": [{"id": f"{base}/iiif/{v.id}", "type": "ImageService3", "profile": "level1"}]})
    body = {
        "@context": "http://iiif.io/api/presentation/3/context.json",
        "id": f"{base}/manifest.json",
        "type": "Manifest",
        "label": {"en": [f"tessera result {job.id}"]},
        "metadata": [{"label": {"en": [k]}, "value": {"en": [str(res.attrs.get(k))]}}
                     for k in ("basis", "encoding") if k in res.attrs],
        **publication_fields(publication_of(res)),
        "rendering": [{"id": f"{base}/viewer/", "type": "Text", "format": "text/html",
                       "label": {"en": ["eRTI viewer (WebGL)"]}}],
        "items": [{"id": canvas, "type": "Canvas", "width": res.width, "height": res.height,
                   "items": [{"id": f"{canvas}/page/1", "type": "AnnotationPage", "items": [{
                       "id": f"{canvas}/page/1/annotation/1", "type": "Annotation", "motivation": "painting",
                       "body": {"type": "Choice", "items": items}, "target": canvas}]}]}],
    }
    return JSONResponse(body, media_type="application/ld+json", headers={"Cache-Control": "private, max-age=300"})


@router.get("/{job_id}/iiif/{layer}")
def iiif_base(job: ResultJob, layer: str, request: Request) -> RedirectResponse:
    _renderer(request, job, layer)
    return RedirectResponse(f"{request.url.path}/info.json", status_code=303)


@router.get("/{job_id}/iiif/{layer}/info.json")
def iiif_info(job: ResultJob, layer: str, request: Request, settings: SettingsDep) -> JSONResponse:
    r = _renderer(request, job, layer)
    body = info_json(f"{_base(request, settings, job.id)}/iiif/{layer}", r.width, r.height, r.view.fmt)
    return JSONResponse(body, media_type=f'application/ld+json;profile="{IMAGE_CONTEXT}"',
                        headers={"Cache-Control": "private, max-age=300"})


@router.get("/{job_id}/iiif/{layer}/{region}/{size}/{rotation}/{quality}.{fmt}")
def iiif_image(job: ResultJob, layer: str, region: str, size: str, rotation: str, quality: str, fmt: str,
               request: Request, settings: SettingsDep) -> Response:
    """IIIF Image API 3.0 image request, rendered from the result's pyramid."""
    r = _renderer(request, job, layer)
    try:
        x, y, w, h = parse_region(region, r.width, r.height)
        side = settings.iiif_upscale_side
        ow, oh = parse_size(size, w, h, most=(max(r.width, side), max(r.height, side)))
        with request.app.state.image_slots.hold(*request.state.holders):
            image = finish(r.render(x, y, w, h, ow, oh), rotation, quality)
            data, media = encode(image, fmt)
    except IIIFError as exc:
        raise HTTPException(exc.status, detail=str(exc)) from None
    return Response(data, media_type=media, headers={"Cache-Control": "private, max-age=3600"})


@router.post("/{job_id}/viewer-token")
def viewer_token(job: KeyResultJob, request: Request, settings: SettingsDep) -> dict:
    """A link to the viewer that works in a browser for ``viewer_token_seconds`` (no header needed).

    Asked for with the API key (a token cannot renew itself); it opens the viewer, the manifest and
    the IIIF images of this one result, and dies when that key is revoked.
    """
    token, expires = make_token(request.app.state.secret, job.id, request.state.api_key_id,
                                settings.viewer_token_seconds)
    return {"token": token, "expires_at": expires,
            "url": f"{_base(request, settings, job.id)}/viewer/?token={token}"}


@router.get("/{job_id}/viewer")
def viewer_redirect(job: ResultJob, request: Request) -> RedirectResponse:
    query = f"?{request.url.query}" if request.url.query else ""
    return RedirectResponse(f"{request.url.path}/{query}", status_code=307)


@router.get("/{job_id}/viewer/{path:path}")
def viewer_file(job: ResultJob, path: str, request: Request, settings: SettingsDep) -> Response:
    """The WebGL eRTI viewer of the static export, and the files it reads."""
    if "\x00" in path:  # no file has it (a path with it is an error of the OS call, not a 404)
        raise HTTPException(404, detail=f"{path!r} not found in the viewer of result {job.id}")
    if is_url(job.result_path):
        rel = posixpath.normpath(path or "index.html")
        if rel.startswith(("/", "..")) or "\\" in rel:
            raise HTTPException(404, detail=f"{path!r} not found in the viewer of result {job.id}")
        response = _store_file(request, job, f"export/{rel}", what="viewer",
                               media_type=mimetypes.guess_type(rel)[0] or "application/octet-stream")
    else:
        response = _local_viewer_file(job, path)
    if (path or "").endswith(".json"):  # IIIF ids: the request's own base, not the export's default
        response = _rebased(request, job, path, response, f"{_base(request, settings, job.id)}/viewer/")
    token = request.query_params.get("token")
    if token and not path:
        response.set_cookie(_cookie(job.id), token, max_age=settings.viewer_token_seconds, httponly=True,
                            samesite="strict",
                            path=f"{settings.api_prefix}/results/{job.id}/")
    return response


def _rebased(request: Request, job: models.Job, path: str, response: Response, base: str) -> Response:
    """A JSON file of the static export with its IIIF ids under ``base`` (:func:`api.iiif.rebase_export_json`)."""
    if isinstance(response, FileResponse):
        raw = Path(response.path).read_bytes()
    else:  # streamed from the object store (checked there): read the small JSON file whole
        storage = request.app.state.storage
        where = f"{job.result_path.rstrip('/').rsplit('/', 1)[0]}/export/{posixpath.normpath(path)}"
        raw = storage.fs.cat_file(store_path(where))
    return Response(rebase_export_json(raw, base), media_type="application/json")


def _store_file(request: Request, job: models.Job, rel: str, *, media_type: str, what: str,
                filename: str | None = None) -> Response:
    """A file of the job's folder in the object store (beside its result), streamed."""
    storage = request.app.state.storage
    where = f"{job.result_path.rstrip('/').rsplit('/', 1)[0]}/{rel}"
    try:
        return storage.stream(store_path(where), filename=filename, media_type=media_type)
    except FileNotFoundError:
        raise HTTPException(404, detail=f"{rel!r} not found in the {what} of result {job.id} (the job ran with "
                                        "export=false or the export failed: see the job's logs)") from None


def _local_viewer_file(job: models.Job, path: str) -> Response:
    root = _export_dir(job).resolve()
    if not root.is_dir():
        raise HTTPException(404, detail=f"result {job.id} has no viewer: the job ran with export=false or the "
                                        "export failed (see the job's logs)")
    target = (root / (path or "index.html")).resolve()
    if not target.is_relative_to(root) or not target.is_file():
        raise HTTPException(404, detail=f"{path!r} not found in the viewer of result {job.id}")
    media = mimetypes.guess_type(target.name)[0] or "application/octet-stream"
    return FileResponse(target, media_type=media)
