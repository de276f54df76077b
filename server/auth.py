"""Bearer API tokens: created once (shown once), stored as SHA-256 digests, each bound to a tenant.

Tokens are 256 random bits, so a fast digest is enough (a slow password hash defends low-entropy secrets).
A server with no active token and ``require_auth`` off treats every caller as the ``default`` tenant; the
server refuses to bind anything but loopback in that state (see ``app.check_bind``).
"""

from __future__ import annotations

import hashlib
import ipaddress
import secrets
from dataclasses import dataclass

from nbvh.server.store.jobs import JobStore

TOKEN_PREFIX = "nbvh_"
DEFAULT_TENANT = "default"


class Unauthenticated(Exception):
    """No valid credentials (gRPC UNAUTHENTICATED, HTTP 401)."""


@dataclass(frozen=True)
class NewToken:
    id: str
    tenant: str
    secret: str


def hash_token(secret: str) -> str:
    return hashlib.sha256(secret.encode()).hexdigest()


def create_token(store: JobStore, tenant: str, description: str = "") -> NewToken:
    if not tenant or len(tenant) > 128 or not tenant.replace("-", "").replace("_", "").replace(".", "").isalnum():
        raise ValueError("tenant: 1..128 characters of letters, digits, '-', '_' or '.'")
    token_id = secrets.token_hex(4)
    secret = f"{TOKEN_PREFIX}{token_id}_{secrets.token_urlsafe(32)}"
    store.add_token(token_id, tenant, hash_token(secret), description)
    return NewToken(token_id, tenant, secret)


OPEN_CALLER = "open"
"""The token key of every caller of a server in open mode (no tokens exist): they share one."""


class Authenticator:
    def __init__(self, store: JobStore, require_auth: bool = False):
        self.store = store
        self.require_auth = require_auth

    def open_mode(self) -> bool:
        """True when callers need no token (no active token exists and auth is not required)."""
        return not self.require_auth and not self.store.has_tokens()

    def tenant_for(self, authorization: str | None) -> str:
        """The tenant of an ``Authorization`` header value ("Bearer <token>"); raises Unauthenticated."""
        return self.caller(authorization)[0]

    def caller(self, authorization: str | None) -> tuple[str, str]:
        """(tenant, token key) of an ``Authorization`` header value; the key names the token without revealing it
        (the first 16 hex digits of the hash the store keeps; ``OPEN_CALLER`` in open mode). Raises
        Unauthenticated."""
        if not authorization:
            if self.open_mode():
                return DEFAULT_TENANT, OPEN_CALLER
            raise Unauthenticated("missing bearer token (Authorization: Bearer nbvh_...)")
        scheme, _, secret = authorization.partition(" ")
        if scheme.lower() != "bearer" or not secret.strip():
            raise Unauthenticated("Authorization must be 'Bearer <token>'")
        hashed = hash_token(secret.strip())
        tenant = self.store.token_tenant(hashed)
        if tenant is None:
            raise Unauthenticated("unknown or revoked token")
        return tenant, hashed[:16]


def is_loopback(host: str) -> bool:
    if host in ("localhost", ""):
        return host == "localhost"
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False
