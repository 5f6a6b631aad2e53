"""Tokens as presented over HTTP: ``Authorization: Bearer <token>``, compared in constant time.

One reading for every endpoint of the master (the control API, the space endpoint, the
agents'): a header of another scheme, a bare token, or one with other than printable ASCII in
it (our tokens are URL-safe base64) is no token, answered 401 like a wrong one; it never
reaches a comparison that would fail on it (``compare_digest`` raises on non-ASCII str).
"""

from __future__ import annotations

import secrets


def bearer_token(header: str) -> str | None:
    """The token of an ``Authorization`` header's value, or None."""
    scheme, _, token = header.strip().partition(" ")
    token = token.strip()
    if scheme.lower() != "bearer" or not token or not token.isascii() or not token.isprintable():
        return None
    return token


def matches(given: str | None, token: str) -> bool:
    """``given`` is ``token`` (constant-time; any string, None is no)."""
    return given is not None and secrets.compare_digest(given.encode(), token.encode())
