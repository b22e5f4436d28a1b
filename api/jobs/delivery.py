"""The ended jobs' callbacks: claimed in the database, then POSTed, signed, from a bounded pool.

Each tick of the runner hands the ended jobs whose callback is not yet sent to the pool
(:meth:`CallbackDelivery.send`, which never waits for a remote); ``callback_workers`` send at once,
each with ``callback_attempts`` tries and backoff, to the address checked again at send time
(:func:`api.callbacks.resolve`). The job's ``callback_state`` says ``sending``, ``delivered`` or
``failed``, and its log how many tries it took (never the remote's answer).
"""

from __future__ import annotations

import json
import logging
import threading
from concurrent.futures import ThreadPoolExecutor

from sqlalchemy import select, update
from sqlalchemy.orm import Session, sessionmaker

from api import models
from api.callbacks import CallbackRefused, institution_secret, post, resolve
from api.jobs.records import TERMINAL, add_log
from api.schemas.jobs import job_public
from api.settings import Settings

logger = logging.getLogger(__name__)

__all__ = ["CallbackDelivery"]


class CallbackDelivery:
    """The pool that sends the callbacks; ``stopped`` (set when the service stops) ends the waits."""

    def __init__(self, settings: Settings, factory: sessionmaker[Session], secret: bytes,
                 stopped: threading.Event):
        self.settings, self.factory, self.secret, self.stopped = settings, factory, secret, stopped
        self.pool = ThreadPoolExecutor(settings.callback_workers, thread_name_prefix="tessera-callback")
        self._sending: set[str] = set()

    def send(self) -> None:
        """Hand the ended jobs' callbacks to the pool (at most ``callback_workers * 4`` in it)."""
        free = self.settings.callback_workers * 4 - len(self._sending)
        if free <= 0:
            return
        with self.factory() as s:
            rows = s.scalars(select(models.Job).where(
                models.Job.status.in_(TERMINAL), models.Job.callback_url.is_not(None),
                models.Job.callback_state.is_(None)).limit(free)).all()
            for job in rows:
                if not s.execute(update(models.Job).where(models.Job.id == job.id,
                                                          models.Job.callback_state.is_(None))
                                 .values(callback_state="sending")).rowcount:
                    s.rollback()
                    continue
                s.commit()
                job.callback_state = "sending"
                body = json.dumps(job_public(job).model_dump(mode="json")).encode()
                self._sending.add(job.id)
                self.pool.submit(self.deliver, job.id, job.institution_id, job.callback_url, body)

    def _tries(self, job_id: str, url: str, body: bytes, secret: bytes) -> tuple[str, int]:
        """POST until a 2xx, a refusal or ``callback_attempts`` tries; (state, tries)."""
        settings = self.settings
        tried = 0
        for attempt in range(settings.callback_attempts):
            if attempt and self.stopped.wait(settings.callback_backoff_seconds * 2 ** (attempt - 1)):
                break
            tried += 1
            try:
                target = resolve(url, settings.callback_allow_hosts)  # again: DNS may have changed
                code = post(target, body, secret, timeout=settings.callback_timeout_seconds)
            except CallbackRefused as exc:
                logger.warning("job %s: callback refused: %s", job_id, exc)
                break
            except Exception as exc:  # the remote's trouble: retried, then failed (server log only)
                logger.info("job %s: callback attempt %d: %s: %s", job_id, tried, type(exc).__name__, exc)
                continue
            logger.info("job %s: callback attempt %d: HTTP %d", job_id, tried, code)
            if 200 <= code < 300:
                return "delivered", tried
        return "failed", tried

    def deliver(self, job_id: str, institution_id: str, url: str, body: bytes) -> str:
        """Send one callback with retries and backoff (in the pool); the job's state: delivered or failed."""
        state = "failed"
        try:
            state, tried = self._tries(job_id, url, body, institution_secret(self.secret, institution_id))
            with self.factory() as s:
                s.execute(update(models.Job).where(models.Job.id == job_id).values(callback_state=state))
                add_log(s, job_id, f"callback {state} ({tried} attempt{'s' if tried != 1 else ''})",
                        "info" if state == "delivered" else "warning")
                s.commit()
        except Exception:  # never let a pool thread die silently
            logger.exception("job %s: callback bookkeeping failed", job_id)
        finally:
            self._sending.discard(job_id)
        return state

    def shutdown(self, *, wait: bool = False) -> None:
        """Stop the pool; the callbacks not yet sent are cancelled (their state stays ``sending``)."""
        self.pool.shutdown(wait=wait, cancel_futures=not wait)
