"""Job callbacks: only to public addresses, signed, sent from a bounded pool with retries.

A callback URL is checked when the job is submitted and again when it is sent: its host is resolved
once and *every* address must be public (``ipaddress``'s ``is_global``, not in 192.0.0.0/24; an IPv6
address's embedded IPv4 too: mapped, compatible, NAT64, 6to4, Teredo) unless the host or its
network is in ``callback_allow_hosts``; port 0 is refused. The request then goes to the address that was checked (the
URL's host kept in ``Host`` and in TLS's SNI), so a second resolution cannot point it elsewhere
(DNS rebinding); redirects are not followed.

The body is the job's public JSON; ``X-Tessera-Signature: sha256=<hex>`` is its HMAC-SHA256 with the
institution's callback secret (``GET /institutions/me/callback-secret``).
"""

from __future__ import annotations

import hashlib
import hmac
import ipaddress
import socket
from dataclasses import dataclass
from urllib.parse import urlsplit, urlunsplit


class CallbackRefused(ValueError):
    """The callback URL may not be used; the message says why, in one line."""


@dataclass(frozen=True)
class Target:
    url: str
    host: str
    port: int
    address: str  # the checked address the request connects to


def _allowed(host: str, ip: ipaddress._BaseAddress, allow: list[str]) -> bool:
    for entry in allow:
        entry = entry.strip().lower()
        if not entry:
            continue
        if entry == host.lower():
            return True
        try:
            if ip in ipaddress.ip_network(entry, strict=False):
                return True
        except ValueError:  # a host name entry
            continue
    return False


_NAT64 = (ipaddress.ip_network("64:ff9b::/96"), ipaddress.ip_network("64:ff9b:1::/48"))
_COMPATIBLE = ipaddress.ip_network("::/96")  # deprecated IPv4-compatible addresses (::a.b.c.d)
_IETF = ipaddress.ip_network("192.0.0.0/24")  # IETF protocol assignments: none is a callback host


def addresses_of(ip: ipaddress._BaseAddress) -> list[ipaddress._BaseAddress]:
    """``ip`` and every IPv4 address it carries (mapped, compatible, NAT64, 6to4, Teredo server and client):
    a callback goes out only when all of them are public."""
    out = [ip]
    if isinstance(ip, ipaddress.IPv6Address):
        low = ipaddress.IPv4Address(int(ip) & 0xFFFFFFFF)
        if ip.ipv4_mapped is not None:
            out.append(ip.ipv4_mapped)
        if ip in _COMPATIBLE or any(ip in net for net in _NAT64):
            out.append(low)
        if ip.sixtofour is not None:
            out.append(ip.sixtofour)
        if ip.teredo is not None:
            out.extend(ip.teredo)
    return out


def public(ip: ipaddress._BaseAddress) -> bool:
    """Every address ``ip`` is or carries is global, and none is an IETF protocol assignment (192.0.0.0/24)."""
    return all(a.is_global and not (a.version == 4 and a in _IETF) for a in addresses_of(ip))


def resolve(url: str, allow: list[str]) -> Target:
    """Resolve a callback URL's host once and check every address; :class:`CallbackRefused` if not allowed."""
    parts = urlsplit(url)
    if parts.scheme not in ("http", "https") or not parts.hostname:
        raise CallbackRefused(f"callback_url {url!r}: give an http(s) URL with a host name")
    host = parts.hostname
    try:
        port = parts.port if parts.port is not None else (443 if parts.scheme == "https" else 80)
        if port == 0:
            raise ValueError(port)
    except ValueError:
        raise CallbackRefused(f"callback_url {url!r}: the port is not a number from 1 to 65535") from None
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except (socket.gaierror, UnicodeError, OSError):
        raise CallbackRefused(f"callback_url host {host!r} does not resolve: give a public host name") from None
    addresses = list(dict.fromkeys(info[4][0] for info in infos))
    for address in addresses:
        ip = ipaddress.ip_address(address.split("%")[0])
        if not public(ip) and not any(_allowed(host, a, allow) for a in addresses_of(ip)):
            raise CallbackRefused(f"callback_url host {host!r} resolves to {address}, which is not a public "
                                  "address: callbacks go to public hosts only (the operator may allow it in "
                                  "callback_allow_hosts)")
    if not addresses:
        raise CallbackRefused(f"callback_url host {host!r} has no address: give a public host name")
    return Target(url=url, host=host, port=port, address=addresses[0])


def signature(secret: bytes, body: bytes) -> str:
    return "sha256=" + hmac.new(secret, body, hashlib.sha256).hexdigest()


def institution_secret(app_secret: bytes, institution_id: str) -> bytes:
    """The institution's callback secret (derived from the service's secret key; stable)."""
    return hmac.new(app_secret, f"callback-secret:{institution_id}".encode(), hashlib.sha256).hexdigest().encode()


def post(target: Target, body: bytes, secret: bytes, *, timeout: float) -> int:
    """POST ``body`` to the checked address of ``target``; returns the HTTP status (raises httpx errors)."""
    import httpx  # lazy: httpx, loaded when post() runs

    parts = urlsplit(target.url)
    literal = f"[{target.address}]" if ":" in target.address else target.address
    netloc = f"{literal}:{target.port}"
    direct = urlunsplit((parts.scheme, netloc, parts.path or "/", parts.query, ""))
    default_port = 443 if parts.scheme == "https" else 80
    host_header = target.host if target.port == default_port else f"{target.host}:{target.port}"
    headers = {"Host": host_header, "Content-Type": "application/json", "User-Agent": "tessera-callback",
               "X-Tessera-Signature": signature(secret, body)}
    with httpx.Client(timeout=timeout, follow_redirects=False, trust_env=False) as client:
        request = client.build_request("POST", direct, content=body, headers=headers,
                                       extensions={"sni_hostname": target.host} if parts.scheme == "https" else {})
        return client.send(request).status_code
