"""API keys: ``tsk_<prefix>_<secret>``; the database keeps the prefix (to find the row) and a SHA-256.

Keys carry 256 bits of randomness, so a plain SHA-256 is enough (no password stretching needed);
comparison is constant-time.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets


def new_key() -> tuple[str, str, str]:
    """Return ``(key, prefix, hash)`` for a fresh API key; only ``key`` is shown, once."""
    prefix = secrets.token_hex(6)
    key = f"tsk_{prefix}_{secrets.token_urlsafe(32)}"
    return key, prefix, hash_key(key)


def hash_key(key: str) -> str:
    return hashlib.sha256(key.encode()).hexdigest()


def split_prefix(key: str) -> str | None:
    parts = key.split("_")
    if len(parts) < 3 or parts[0] != "tsk" or len(parts[1]) != 12:
        return None
    return parts[1]


def key_matches(key: str, stored_hash: str) -> bool:
    return hmac.compare_digest(hash_key(key), stored_hash)
