"""Running the app under uvicorn with timeouts that hold against slow clients.

uvicorn closes idle keep-alive connections (``keep_alive_seconds``) but waits for a request's headers
as long as a byte arrives now and then (slow-loris). :func:`protocol` adds that bound: a connection
whose next request's headers are not complete ``header_timeout_seconds`` after it opened (or after the
previous response) is closed. A body that stops arriving for ``header_timeout_seconds`` is cut by
:class:`api.limits.BodyLimit` (408).
"""

from __future__ import annotations

import uvicorn
from uvicorn.protocols.http.h11_impl import H11Protocol

from api.settings import Settings


def protocol(header_timeout: float) -> type[H11Protocol]:
    """uvicorn's h11 protocol with a deadline on each request's headers."""

    class HeaderDeadline(H11Protocol):
        _deadline = None

        def _arm(self) -> None:
            self._disarm()
            self._deadline = self.loop.call_later(header_timeout, self._too_slow)

        def _disarm(self) -> None:
            if self._deadline is not None:
                self._deadline.cancel()
                self._deadline = None

        def _too_slow(self) -> None:
            self._deadline = None
            waiting = self.cycle is None or self.cycle.response_complete
            if waiting and not self.transport.is_closing():
                self.transport.close()

        def connection_made(self, transport) -> None:  # type: ignore[override]
            super().connection_made(transport)
            self._arm()

        def handle_events(self) -> None:
            before = self.cycle
            super().handle_events()
            if self.cycle is not before:  # a request's headers are complete
                self._disarm()

        def on_response_complete(self) -> None:
            self._arm()  # before: uvicorn may start a pipelined request in there
            super().on_response_complete()

        def connection_lost(self, exc) -> None:
            self._disarm()
            super().connection_lost(exc)

    return HeaderDeadline


def run(app, settings: Settings, *, host: str, port: int, log_level: str = "info") -> None:
    """Serve ``app`` with the settings' timeouts (headers, keep-alive, graceful stop)."""
    uvicorn.run(app, host=host, port=port, log_level=log_level, timeout_graceful_shutdown=20,
                proxy_headers=False,  # X-Forwarded-* only from settings.trusted_proxies (api.main)
                timeout_keep_alive=settings.keep_alive_seconds, http=protocol(settings.header_timeout_seconds))
