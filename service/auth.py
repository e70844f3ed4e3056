"""API keys: with keys set, a request needs ``Authorization: Bearer <key>``.

    scatterdet serve --api-key-file /etc/scatterdet/keys     # one key per line
    SCATTERDET_API_KEY=key1,key2 scatterdet serve            # or comma-separated

Every path needs a key except :data:`OPEN_PATHS`: ``/healthz`` and ``/readyz`` (probes) and
``GET /viewer`` (the page; a browser cannot send a header with a page load, so the page asks
for the key and sends it with its upload to ``POST /detect``). Several keys may be valid at
once (rotation: add the new key, move the clients, remove the old one, restart).

A key is compared in constant time (``hmac.compare_digest`` of SHA-256 digests, against every
key, so neither a key's length nor which key matched shows in the timing). A missing or wrong
key is answered 401 ``application/problem+json`` with ``WWW-Authenticate: Bearer`` before
the request body is read. Keys are held as digests only and never logged; errors about a key
file name the file and the line, never the key.
"""

from __future__ import annotations

import hashlib
import hmac
import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from service.problems import PROBLEM_JSON, problem_bytes

ENV_API_KEY = "SCATTERDET_API_KEY"
"""Environment variable with the service's keys, comma-separated."""

OPEN_PATHS = frozenset({"/healthz", "/readyz", "/viewer"})
"""Paths answered without a key."""

SECURITY_SCHEME = "bearerAuth"
"""The name of the bearer scheme in the OpenAPI document."""

REALM = "scatterdet"


def _key_error(key: str) -> str | None:
    """Why ``key`` cannot be a key (it must be sent in a header token), or None."""
    if not key:
        return "the key is empty"
    if any(not 0x21 <= ord(c) <= 0x7E for c in key):
        return "a key is printable ASCII without spaces"
    return None


@dataclass(frozen=True)
class ApiKeys:
    """The accepted keys as SHA-256 digests; source: where they came from ("API key file
    PATH" or the environment variable's name), for messages."""

    digests: tuple[bytes, ...]
    source: str

    @classmethod
    def of(cls, keys: Iterable[tuple[str, str]], source: str) -> ApiKeys:
        """The keys of ``source``, given as (where, key) pairs (where: "line 3", for
        messages); ValueError naming the source and where when there is none or one is
        unusable."""
        digests = []
        for where, key in keys:
            why = _key_error(key)
            if why is not None:
                raise ValueError(f"{source}, {where}: {why}")
            digests.append(hashlib.sha256(key.encode("ascii")).digest())
        if not digests:
            raise ValueError(f"{source} holds no key")
        return cls(tuple(digests), source)

    def __len__(self) -> int:
        return len(self.digests)

    def describe(self) -> str:
        """What a log says of them: how many, from where, and what stays open."""
        return (f"API keys required: {len(self)} key(s) from {self.source}; open without one: "
                f"{', '.join(sorted(OPEN_PATHS))}")

    def accepts(self, token: bytes) -> bool:
        """Whether ``token`` is one of the keys: its digest compared with every key's in
        constant time."""
        digest = hashlib.sha256(token).digest()
        found = False
        for key in self.digests:
            found |= hmac.compare_digest(digest, key)
        return found


def read_key_file(path: str | Path) -> ApiKeys:
    """The keys of a key file: one per line, blank lines and lines starting with ``#``
    ignored, surrounding whitespace stripped. ValueError naming the file (and the line) when
    it cannot be read, holds no key or an unusable one."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        why = exc.strerror if isinstance(exc, OSError) and exc.strerror else type(exc).__name__
        raise ValueError(f"API key file {path}: cannot read it ({why})") from None
    keys = [(f"line {number}", line.strip())
            for number, line in enumerate(text.splitlines(), start=1)
            if line.strip() and not line.strip().startswith("#")]
    if not keys:
        raise ValueError(f"API key file {path} holds no key (one key per line; blank lines "
                         "and lines starting with # are ignored)")
    return ApiKeys.of(keys, f"API key file {path}")


def load_api_keys(key_file: str | Path | None,
                  environ: Mapping[str, str] | None = None) -> ApiKeys | None:
    """The service's keys: those of ``key_file`` or of :data:`ENV_API_KEY` in ``environ``
    (default ``os.environ``), comma-separated; None when neither is given. ValueError when
    both are (which would win is not obvious), or when the one given holds no usable key."""
    environ = os.environ if environ is None else environ
    value = environ.get(ENV_API_KEY)
    if key_file is not None and value is not None:
        raise ValueError(f"give the API keys either in --api-key-file or in {ENV_API_KEY}, "
                         "not both")
    if key_file is not None:
        return read_key_file(key_file)
    if value is None:
        return None
    keys = [(f"key {i}", k.strip()) for i, k in enumerate(value.split(","), start=1)
            if k.strip()]
    if not keys:
        raise ValueError(f"{ENV_API_KEY} is set but holds no key (comma-separated keys)")
    return ApiKeys.of(keys, ENV_API_KEY)


def bearer_token(headers: Iterable[tuple[bytes, bytes]]) -> bytes | None:
    """The token of the first ``Authorization: Bearer <token>`` of ASGI ``headers``, or
    None (no such header, another scheme, or no token)."""
    for name, value in headers:
        if name == b"authorization":
            scheme, _, token = value.strip().partition(b" ")
            token = token.strip()
            return token if scheme.lower() == b"bearer" and token else None
    return None


class ApiKeyMiddleware:
    """Answers 401 to a request without one of ``keys`` (see module doc), before the app
    reads a byte of its body (``Connection: close``: the rest of an upload is not taken)."""

    def __init__(self, app: Any, keys: ApiKeys, open_paths: Iterable[str] = OPEN_PATHS) -> None:
        self.app = app
        self.keys = keys
        self.open_paths = frozenset(open_paths)

    async def __call__(self, scope: dict[str, Any], receive: Any, send: Any) -> None:
        if scope["type"] != "http" or scope.get("path") in self.open_paths:
            await self.app(scope, receive, send)
            return
        token = bearer_token(scope.get("headers", ()))
        if token is not None and self.keys.accepts(token):
            await self.app(scope, receive, send)
            return
        if token is None:
            detail = "this service needs an API key: send it as 'Authorization: Bearer <key>'"
            challenge = f'Bearer realm="{REALM}"'
        else:
            detail = "the bearer key is not one of this service's keys"
            challenge = f'Bearer realm="{REALM}", error="invalid_token"'
        body = problem_bytes(401, "unauthorized", "Unauthorized", detail)
        await send({"type": "http.response.start", "status": 401,
                    "headers": [(b"content-type", PROBLEM_JSON.encode()),
                                (b"content-length", str(len(body)).encode()),
                                (b"www-authenticate", challenge.encode()),
                                (b"connection", b"close")]})
        await send({"type": "http.response.body", "body": body})
