"""The control API's token, presented as a bearer header or as the view's sign-in cookie.

The CLI and scripts send ``Authorization: Bearer <token>``. A browser cannot put a header on
the page it navigates to, nor on an ``EventSource``, so the view's sign-in form (``POST
/v1/signin``, the token in the form body, never in a URL) sets the cookie ``rune_token``:
``HttpOnly`` (no script reads it), ``SameSite=Strict`` (no other site's page sends it),
``Path=/``. Every comparison is constant-time.

A cookie is sent by the browser on its own, also to a request another page on this host makes
(SameSite counts 127.0.0.1:other-port as the same site), so a call that changes anything
(anything but GET and HEAD) authenticated by the cookie alone must also carry the header
``X-Rune-View``: a page of another origin cannot add it without a CORS preflight, which this
server never grants, and a plain HTML form cannot add it at all.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Annotated

from fastapi import Depends, HTTPException, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from rune_master.tokens import bearer_token, matches

#: The sign-in cookie's name.
COOKIE = "rune_token"
#: The header a cookie-authenticated call that changes anything must carry (any value).
CSRF_HEADER = "x-rune-view"
_SAFE = frozenset({"GET", "HEAD"})

bearer = HTTPBearer(auto_error=False)
Credentials = Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)]


def cookie_ok(request: Request, token: str) -> bool:
    """The request carries the sign-in cookie with the token (and, unless it only reads, the
    :data:`CSRF_HEADER`)."""
    if not matches(request.cookies.get(COOKIE), token):
        return False
    return request.method in _SAFE or CSRF_HEADER in request.headers


def authorised(request: Request, token: str) -> bool:
    """Bearer header or sign-in cookie: for the routes outside the app-wide dependency."""
    if matches(bearer_token(request.headers.get("authorization", "")), token):
        return True
    return cookie_ok(request, token)


def token_checker(token: str) -> Callable:
    """The control API's app-wide dependency: 401 unless the bearer header or the sign-in
    cookie holds the token."""

    def check(request: Request, creds: Credentials) -> None:
        if creds is not None and matches(creds.credentials, token):
            return
        if cookie_ok(request, token):
            return
        raise HTTPException(401, "missing or wrong bearer token",
                            headers={"WWW-Authenticate": "Bearer"})

    return check


def local_path(target: str | None, default: str = "/") -> str:
    """Where to go after signing in: a path on this server only (no scheme, host or ``//``)."""
    if not target or not target.startswith("/") or target.startswith("//") \
            or "\\" in target or any(ord(c) < 0x21 for c in target):
        return default
    return target
