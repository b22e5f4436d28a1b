"""Bounds on what one client can make the service do: body size, request rate, key guessing, headers.

- :class:`BodyLimit` (ASGI middleware) counts the bytes of every request body as they arrive and
  stops at the route's limit with a 413, whatever the client announced (chunked bodies included),
  and drops a body that stops or trickles (:class:`BodyPace`, 408);
- :class:`RateLimit` (requests per institution and minute) and :class:`Lockout` (bad keys per
  client address) are windows counted in the database, shared by every server on it, each event one
  atomic upsert; over the limit: 429 with ``Retry-After``;
- :class:`Slots`: expensive requests (IIIF images) at once per viewer link and API key, per process;
- :class:`SecurityHeaders` (ASGI middleware) adds CSP, ``X-Content-Type-Options``,
  ``X-Frame-Options`` and ``Referrer-Policy`` to every response.
"""

from __future__ import annotations

import asyncio
import math
import re
import threading
import time
from collections import defaultdict
from contextlib import contextmanager

from fastapi import HTTPException
from sqlalchemy import case, delete, select
from sqlalchemy.dialects.postgresql import insert as pg_insert
from sqlalchemy.dialects.sqlite import insert as sqlite_insert
from starlette.responses import JSONResponse

from api import models
from api.settings import Settings


_DECIMAL = re.compile(r"[0-9]{1,18}")


def decimal(text: str | bytes | None) -> int | None:
    """A header's non-negative decimal number (ASCII digits, at most 18 of them), or None: other digits
    (Latin-1 superscripts, Arabic-Indic) and 5000-digit numbers are malformed, not a server error."""
    if text is None:
        return None
    if isinstance(text, bytes):
        text = text.decode("latin-1")
    return int(text) if _DECIMAL.fullmatch(text) else None


class BodyTooLarge(HTTPException):
    def __init__(self, limit: int, what: str):
        super().__init__(413, detail=f"request body is larger than the limit of {limit} bytes for {what}: "
                                     "send less per request or use the resumable uploads (/uploads)")


def body_limit(settings: Settings, method: str, path: str) -> tuple[int | None, str]:
    """The body limit of a route: file uploads ``max_request_bytes``, tus PATCH its own
    ``Upload-Length`` (checked by the route), everything else ``max_json_bytes``."""
    if method == "PATCH" and f"{settings.api_prefix}/uploads/" in path:
        return None, "a resumable upload"
    if method == "POST" and path.endswith(("/files", "/archive")):
        return settings.max_request_bytes, "file uploads (max_request_bytes)"
    return settings.max_json_bytes, "this route (max_json_bytes)"


class BodyTooSlow(HTTPException):
    """408: a request body that stopped, or came slower than the minimum rate (the connection closes)."""

    def __init__(self, detail: str):
        super().__init__(408, detail=detail, headers={"Connection": "close"})


class BodyPace:
    """A body's bytes must keep coming: no gap of ``gap`` seconds, and at least ``rate`` bytes a second
    over each ``window`` seconds spent waiting for them (time the route spends elsewhere, writing what
    it got, does not count against the client)."""

    def __init__(self, gap: float, rate: int, window: float):
        self.gap, self.rate, self.window = gap, rate, window
        self.waited = 0.0  # in this window
        self.got = 0

    async def receive(self, receive):
        """The next message of ``receive``; :class:`BodyTooSlow` when the client is too slow."""
        began = time.monotonic()
        while True:
            timeout = self.gap - (time.monotonic() - began)
            if self.rate:
                timeout = min(timeout, self.window - self.waited)
            t0 = time.monotonic()
            try:
                message = await asyncio.wait_for(receive(), max(timeout, 0.001))
            except asyncio.TimeoutError:
                self.waited += time.monotonic() - t0
                if time.monotonic() - began >= self.gap:
                    raise BodyTooSlow(f"no body bytes for {self.gap:g} s (header_timeout_seconds): send the request "
                                      "at once") from None
                self._check()
                continue
            self.waited += time.monotonic() - t0
            if message["type"] == "http.request":
                self.got += len(message.get("body", b""))
            if self.rate and self.waited >= self.window:
                self._check()
            return message

    def _check(self) -> None:
        """End of a window: refuse a body slower than the rate, else start the next window."""
        if self.got < self.rate * self.waited:
            raise BodyTooSlow(f"request body slower than {self.rate} bytes/s over {self.waited:.3g} s ({self.got} "
                              "bytes; min_body_rate): send it faster (resumable uploads continue from their offset)")
        self.waited, self.got = 0.0, 0


class BodyLimit:
    """Pure ASGI middleware: refuse a body over its route's limit by Content-Length at once, and
    stop reading one without (chunked) at the limit by raising :class:`BodyTooLarge` from
    ``receive`` (the route's body parsing turns it into the 413). Every body, a tus PATCH's too
    (whose size its route checks), must keep arriving (:class:`BodyPace`): a gap of
    ``header_timeout_seconds``, or less than ``min_body_rate`` bytes a second over a window of
    ``body_rate_window_seconds``, is a 408 (:class:`BodyTooSlow`)."""

    def __init__(self, app, settings: Settings):
        self.app = app
        self.settings = settings

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        limit, what = body_limit(self.settings, scope["method"], scope["path"])
        for name, value in scope.get("headers", ()):
            if name == b"content-length" and limit is not None and (decimal(value) or 0) > limit:
                exc = BodyTooLarge(limit, what)
                response = JSONResponse({"detail": exc.detail}, status_code=413, headers={"Connection": "close"})
                return await response(scope, receive, send)
        seen = 0
        done = False
        pace = BodyPace(self.settings.header_timeout_seconds, self.settings.min_body_rate,
                        self.settings.body_rate_window_seconds)

        async def counted():
            nonlocal seen, done
            if done:  # after the body: the app waits for a disconnect, as long as it likes
                return await receive()
            message = await pace.receive(receive)
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                done = not message.get("more_body", False)
                if limit is not None and seen > limit:
                    raise BodyTooLarge(limit, what)
            else:
                done = True
            return message

        return await self.app(scope, counted, send)


def _bump(engine, key: str, seconds: float) -> tuple[int, float]:
    """Count one event of ``key`` in the database, atomically (one ``INSERT ... ON CONFLICT DO UPDATE``,
    PostgreSQL and SQLite alike): ``(events in its window, when the window began)``; a window older
    than ``seconds`` starts again at this event."""
    table = models.LimitCounter.__table__
    now = time.time()
    insert = pg_insert if engine.dialect.name == "postgresql" else sqlite_insert
    old = table.c.started < now - seconds  # in DO UPDATE, the row already there
    stmt = insert(table).values(key=key, started=now, count=1).on_conflict_do_update(
        index_elements=[table.c.key],
        set_={"count": case((old, 1), else_=table.c.count + 1), "started": case((old, now), else_=table.c.started)},
    ).returning(table.c.count, table.c.started)
    with engine.begin() as conn:
        count, started = conn.execute(stmt).one()
    return int(count), float(started)


def _peek(engine, key: str, seconds: float) -> tuple[int, float]:
    table = models.LimitCounter.__table__
    with engine.connect() as conn:
        row = conn.execute(select(table.c.count, table.c.started).where(table.c.key == key)).first()
    if row is None or row[1] < time.time() - seconds:
        return 0, time.time()
    return int(row[0]), float(row[1])


def prune(engine, older_than: float = 86400.0) -> None:
    """Drop the counters of windows that ended long ago (the job runner calls it now and then)."""
    table = models.LimitCounter.__table__
    with engine.begin() as conn:
        conn.execute(delete(table).where(table.c.started < time.time() - older_than))


def too_many(detail: str, retry: float) -> HTTPException:
    return HTTPException(429, detail=detail, headers={"Retry-After": str(max(1, math.ceil(retry)))})


class RateLimit:
    """At most ``per_minute`` requests per institution in a window of 60 s, counted in the database:
    every server on it shares the count, and exactly ``per_minute`` pass."""

    def __init__(self, per_minute: int):
        self.per_minute = per_minute

    def hit(self, engine, institution_id: str) -> None:
        count, started = _bump(engine, f"rate:{institution_id}", 60.0)
        if count > self.per_minute:
            raise too_many(f"more than {self.per_minute} requests per minute (requests_per_minute): "
                           "slow down and retry after Retry-After seconds", started + 60.0 - time.time())


class Lockout:
    """A client address that sent ``failures`` bad keys within ``seconds`` is refused until that window
    ends, on every server (counted in the database; the bad key past the limit is refused with 429 too,
    so exactly ``failures`` are tried)."""

    def __init__(self, failures: int, seconds: float):
        self.failures = failures
        self.seconds = seconds

    def _refuse(self, count: int, started: float) -> HTTPException:
        return too_many(f"locked out after {self.failures} bad keys from this address (auth_failures): "
                        "retry after Retry-After seconds with a valid key", started + self.seconds - time.time())

    def check(self, engine, address: str) -> None:
        count, started = _peek(engine, f"auth:{address}", self.seconds)
        if count >= self.failures:
            raise self._refuse(count, started)

    def fail(self, engine, address: str) -> None:
        """Count a bad key; raises 429 when it is past the limit (the caller then says 401)."""
        count, started = _bump(engine, f"auth:{address}", self.seconds)
        if count > self.failures:
            raise self._refuse(count, started)


class Slots:
    """At most ``per_key`` requests at once per key (a viewer token, an API key), in this process:
    the bound on what concurrent expensive requests (IIIF images) of one client can hold in memory."""

    def __init__(self, per_key: int, what: str):
        self.per_key = per_key
        self.what = what
        self.busy: dict[str, int] = defaultdict(int)
        self.lock = threading.Lock()

    @contextmanager
    def hold(self, *keys: str):
        """Take one slot of each key (429 when one is full), for the block."""
        with self.lock:
            if any(self.busy[k] >= self.per_key for k in keys):
                raise too_many(f"more than {self.per_key} {self.what} at once for this key or viewer link: "
                               "wait for the others to finish", 1)
            for k in keys:
                self.busy[k] += 1
        try:
            yield
        finally:
            with self.lock:
                for k in keys:
                    self.busy[k] -= 1
                    if not self.busy[k]:
                        del self.busy[k]


_CSP = ("default-src 'self'; script-src 'self'; style-src 'self' 'unsafe-inline'; img-src 'self' data: blob:; "
        "connect-src 'self'; font-src 'self'; object-src 'none'; base-uri 'none'; form-action 'self'; "
        "frame-ancestors 'self'")
# FastAPI's /docs page loads Swagger UI from jsDelivr and starts it with an inline script
_DOCS_CSP = ("default-src 'self'; script-src 'self' 'unsafe-inline' https://cdn.jsdelivr.net; "
             "style-src 'self' 'unsafe-inline' https://cdn.jsdelivr.net; img-src 'self' data: https:; "
             "connect-src 'self'; object-src 'none'; base-uri 'none'; frame-ancestors 'self'")


class SecurityHeaders:
    """Pure ASGI middleware adding the security headers to every response."""

    def __init__(self, app, docs_path: str = "/docs"):
        self.app = app
        self.docs_path = docs_path

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        csp = _DOCS_CSP if scope["path"].startswith(self.docs_path) else _CSP

        async def with_headers(message):
            if message["type"] == "http.response.start":
                headers = list(message.get("headers", []))
                present = {k.lower() for k, _ in headers}
                for k, v in ((b"content-security-policy", csp), (b"x-content-type-options", "nosniff"),
                             (b"x-frame-options", "SAMEORIGIN"), (b"referrer-policy", "no-referrer")):
                    if k not in present:
                        headers.append((k, v.encode()))
                message = {**message, "headers": headers}
            await send(message)

        return await self.app(scope, receive, with_headers)
