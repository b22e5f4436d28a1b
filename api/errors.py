"""Library errors as the service says them: one table, for the requests and for the jobs.

:data:`ERRORS` maps each error class to the HTTP status of a request that raised it and to whether
the tenant reads its message in full. The first row whose class the error is counts, so the table
runs from the most specific class to the most general:

- an error the tenant can act on (bad input, a refused upload, a store that did not answer) is said
  in full: the request's ``detail`` (with the problems of a capture set listed) and a failed job's
  ``error``;
- any other exception is the server's: a 500 saying ``internal error (error id ...)``, or a job
  failed with its type, message and an error id; the details, traceback included, are in the
  server's log only.

:func:`add_error_handlers` registers the table's handlers on the app; :func:`tenant_message` is the
one line a failed job shows, with no server path in it.
"""

from __future__ import annotations

import logging
import os
import re
import uuid
from dataclasses import dataclass
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse

from api.storage import UploadRefused
from pipeline.errors import CaptureError, TesseraError
from storage.store import StoreUnavailable

logger = logging.getLogger(__name__)

__all__ = ["ERRORS", "Rule", "add_error_handlers", "relative_paths", "rule_of", "status_of", "tenant_message"]


@dataclass(frozen=True)
class Rule:
    """How the service says one class of errors."""

    error: type[BaseException]
    status: int  #: the HTTP status of a request that raised it (an UploadRefused's own ``status`` wins)
    said: bool  #: the tenant reads the message in full; else an error id points to the server's log


ERRORS: tuple[Rule, ...] = (
    Rule(UploadRefused, 400, said=True),  # its status: 400, 413, 422, 460... as the refusal says
    Rule(CaptureError, 422, said=True),  # every problem listed, each naming its file (and line)
    Rule(StoreUnavailable, 503, said=True),  # the object store did not answer: check it, try again
    Rule(TesseraError, 422, said=True),  # any other input or request the library refused
    Rule(Exception, 500, said=False),  # the server's fault
)


def rule_of(exc: BaseException) -> Rule:
    """The first row of :data:`ERRORS` whose class ``exc`` is."""
    return next(rule for rule in ERRORS if isinstance(exc, rule.error))


def status_of(exc: BaseException) -> int:
    """The HTTP status of a request that raised ``exc``."""
    return exc.status if isinstance(exc, UploadRefused) else rule_of(exc).status


def _content(exc: BaseException, request: Request) -> dict:
    if isinstance(exc, CaptureError):
        return {"detail": f"capture set validation failed: {len(exc.problems)} problem(s)",
                "problems": [{"path": Path(str(p.path)).name, "line": p.line, "message": p.message}
                             for p in exc.problems]}
    if rule_of(exc).said:
        return {"detail": str(exc)}
    error_id = uuid.uuid4().hex[:12]
    logger.error("%s %s failed (error id %s)", request.method, request.url.path, error_id, exc_info=exc)
    return {"detail": f"internal error (error id {error_id}); the operator finds the details in the server's log"}


async def _handle(request: Request, exc: Exception) -> JSONResponse:
    return JSONResponse(status_code=status_of(exc), content=_content(exc, request))


def add_error_handlers(app: FastAPI) -> None:
    """One handler per row of :data:`ERRORS` (starlette picks the most specific class an error is)."""
    for rule in ERRORS:
        app.add_exception_handler(rule.error, _handle)


def relative_paths(text: str, root: str | Path) -> str:
    """``text`` with the server's paths under ``root`` (the campaign's capture folder) relative to it,
    and any other absolute path cut to its file name."""
    for prefix in sorted({str(root).rstrip("/"), os.path.realpath(str(root))}, key=len, reverse=True):
        text = text.replace(prefix + "/", "").replace(prefix, ".")
    return re.sub(r"(?<![\w.:/])/(?:[\w.+-]+/)+([\w.+-]+)", r"\1", text)


def tenant_message(exc: BaseException, campaign_dir: str | Path) -> str:
    """One line for the tenant: the real cause (the message; the type too of an error the table does
    not say in full), with no server path in it."""
    if isinstance(exc, CaptureError):
        text = "; ".join(f"{p.path}{f':{p.line}' if p.line else ''}: {p.message}" for p in exc.problems[:20])
        text = f"capture set validation failed: {text}"
    elif rule_of(exc).said:
        text = str(exc)
    else:
        text = f"{type(exc).__name__}: {exc}"
    return relative_paths(" ".join(text.split()), campaign_dir)
