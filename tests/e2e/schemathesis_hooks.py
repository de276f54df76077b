"""Schemathesis hooks for the nbvh REST face (``SCHEMATHESIS_HOOKS=tests.e2e.schemathesis_hooks``).

They add domain knowledge the document cannot carry as JSON Schema, and weaken no check: a schema-valid upload
is a real asset (random bytes are rightly refused as ASSET_NOT_AN_ASSET), its sha256 is the bytes' own, and page
tokens are ones the server could have issued. Only positive cases are changed; negative ones stay as generated.
Created jobs are dry runs, which end in about a second, so event streams of created jobs end too. Created
webhooks point at loopback, the one host the test server sends webhooks to.
"""

from __future__ import annotations

import base64
import hashlib
import json
import re
import tempfile
from pathlib import Path

import schemathesis
from hypothesis import strategies as st

from tests.support.assets import write_test_glb

_ASSET = write_test_glb(Path(tempfile.mkdtemp(prefix="nbvh-st-")) / "asset.glb", seed=5).read_bytes()
_SPEC = json.dumps({"preset": "tiny", "dry_run": True})


def _token(created: float, job_id: str) -> str:
    return base64.urlsafe_b64encode(json.dumps([created, job_id]).encode()).decode()


schemathesis.openapi.format(
    "nbvh-page-token",
    st.builds(_token, st.floats(0, 4e9, allow_nan=False), st.from_regex(r"\A[0-9a-f]{23}\Z")),
)


def _positive(case) -> bool:
    meta = getattr(case, "meta", None)
    return meta is not None and meta.generation.mode.is_positive


_HOOK = {"url": "http://127.0.0.1:9/nbvh-hook", "events": ["job.succeeded"], "description": "contract"}
"""A schema-valid webhook the server accepts (loopback is allowed there; nothing listens on port 9)."""


@schemathesis.hook
def map_case(context, case):
    if case.operation.method.upper() == "POST" and case.operation.path == "/v1/webhooks" and _positive(case):
        case.body = dict(_HOOK)  # a random public host is rightly refused: the server sends only to loopback
        return case
    if case.operation.method.upper() != "POST" or case.operation.path != "/v1/jobs" or not _positive(case):
        return case
    query = dict(case.query or {})
    query.pop("root_file", None)  # names a member of a .zip; the asset is a single .glb
    query["spec"] = _SPEC
    stem = "".join(c for c in str(query.get("filename") or "asset") if c.isalnum())[:40] or "asset"
    if isinstance(case.body, dict):  # multipart
        case.body = {"file": _ASSET, "spec": _SPEC}
        query.pop("filename", None)
    else:
        case.body = _ASSET
        query["filename"] = f"{stem}.glb"
    if "sha256" in query:
        query["sha256"] = hashlib.sha256(_ASSET).hexdigest()
    case.query = query
    return case


_TOKEN = re.compile(r"[!#$%&'*+.^_`|~0-9A-Za-z-]+")
"""An HTTP field name (RFC 9110 token)."""


@schemathesis.hook
def map_headers(context, headers):
    """Drop headers whose names are not HTTP tokens: such a request is not HTTP, and is refused by the HTTP
    server (h11: 400, connection closed) before the API sees it. With a streamed body the client then reads a
    reset, which tests the HTTP library rather than this API."""
    if not headers:
        return headers
    return {name: value for name, value in headers.items() if _TOKEN.fullmatch(name)}
