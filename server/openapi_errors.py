"""Every ``code`` a REST problem+json body can carry, with its HTTP status: the one list the OpenAPI document's
``Problem`` schema enumerates (``tests/server/test_openapi_document.py`` checks that every code the server
raises is in it)."""

from __future__ import annotations

from typing import Any

from nbvh.worker.intake import errors as intake_errors

HTTP_STATUS = {
    "INVALID_ARGUMENT": 400,
    "OUT_OF_RANGE": 416,
    "UNAUTHENTICATED": 401,
    "PERMISSION_DENIED": 403,
    "NOT_FOUND": 404,
    "ALREADY_EXISTS": 409,
    "FAILED_PRECONDITION": 409,
    "RESOURCE_EXHAUSTED": 429,
    "INTERNAL": 500,
    "UNAVAILABLE": 503,
}
"""gRPC status name -> HTTP status."""

SERVICE_CODES: dict[str, tuple[int, str]] = {
    "INVALID_SPEC": (400, "a spec field is malformed or out of range"),
    "BAD_FILENAME": (400, "the file name is not a plain name such as chair.glb"),
    "BAD_CHECKSUM": (400, "sha256 is not 64 lowercase hex digits"),
    "BAD_REQUEST_ID": (400, "the Idempotency-Key is not 1 to 128 of A-Z a-z 0-9 . _ : -"),
    "BAD_PARAMETER": (400, "a query parameter or header is malformed, repeated or out of range"),
    "BAD_FILTER": (400, "the list filter is not state=... / label.<key>=... terms"),
    "BAD_PAGE_TOKEN": (400, "the page token is not one this server issued"),
    "MISSING_FILE": (400, "a multipart upload has no file part"),
    "MISSING_HEADER": (400, "gRPC only: the upload stream did not start with its header"),
    "DUPLICATE_HEADER": (400, "gRPC only: the upload stream sent a second header"),
    "SIZE_MISMATCH": (400, "the upload's length differs from the one announced"),
    "BAD_WEBHOOK_URL": (
        400,
        "a webhook URL that is not http(s), carries credentials, does not resolve or is not public",
    ),
    "BAD_WEBHOOK_EVENTS": (400, "an unknown webhook event type"),
    "BAD_BODY": (400, "REST: the JSON body is not the operation's message, or is over 16 KiB"),
    "CHECKSUM_MISMATCH": (400, "the upload's sha256 differs from the one announced"),
    "UPLOAD_TOO_LARGE": (400, "the upload exceeds the server's max_upload_bytes"),
    "CLIENT_DISCONNECTED": (400, "the client closed the connection before the upload ended"),
    "UNAUTHENTICATED": (401, "no, a malformed, an unknown or a revoked bearer token"),
    "JOB_NOT_FOUND": (404, "no such job for this tenant"),
    "REPORT_NOT_FOUND": (404, "the job has no report, or no report image of that name"),
    "WEBHOOK_NOT_FOUND": (404, "no such webhook for this tenant"),
    "NOT_FOUND": (404, "no resource at this path"),
    "METHOD_NOT_ALLOWED": (405, "the resource exists but not with this method (see Allow)"),
    "REQUEST_ID_REUSED": (409, "the Idempotency-Key was used for a different submission"),
    "NO_GPU_WORKER": (409, "spec.device is GPU but the server has no GPU worker"),
    "JOB_ENDED": (409, "the job already ended; nothing to cancel"),
    "BUNDLE_NOT_READY": (409, "the job has not SUCCEEDED (yet)"),
    "DRY_RUN_HAS_NO_BUNDLE": (409, "a dry run makes a report, never a bundle"),
    "REPORT_NOT_READY": (409, "the job has not SUCCEEDED (yet): only succeeded jobs have reports"),
    "PRESIGN_UNAVAILABLE": (409, "the server keeps bundles on local disk: use /bundle"),
    "BAD_RANGE": (416, "the Range lies outside the bundle"),
    "BAD_OFFSET": (416, "the offset lies past the bundle's end"),
    "TOO_MANY_ACTIVE_JOBS": (429, "the tenant has max_active_jobs_per_tenant queued or running jobs"),
    "TOO_MANY_REQUESTS": (429, "the tenant is over rate_limit_requests_per_s; Retry-After says when to retry"),
    "TOO_MANY_SUBMISSIONS": (429, "the tenant is over rate_limit_submissions_per_min; Retry-After says when to retry"),
    "INTERNAL": (500, "a bug: the server log has the details"),
    "CONSOLE_NOT_BUILT": (503, "/ui: the web console's files were not built (docs/console.md)"),
    "REQUEST_ID_RACE": (503, "a concurrent submission with this key was just deleted; send again"),
}
"""The service's own reason codes: code -> (HTTP status, when)."""

ASSET_CODES: dict[str, tuple[int, str]] = {
    f"ASSET_{value.upper()}": (400, f"the upload itself ({value}; docs/uploads.md)")
    for name, value in vars(intake_errors).items()
    if name.isupper() and isinstance(value, str)
}
"""``ASSET_<CODE>`` for every reason code of the upload intake (``nbvh.worker.intake.errors``)."""

ERROR_CODES: dict[str, tuple[int, str]] = {**SERVICE_CODES, **ASSET_CODES}


def problem_schema() -> dict[str, Any]:
    """The RFC 9457 problem+json body every error answers, its ``code`` one of :data:`ERROR_CODES`."""
    described = "; ".join(f"{code} ({status}): {when}" for code, (status, when) in ERROR_CODES.items())
    return {
        "type": "object",
        "title": "Problem",
        "description": "RFC 9457 problem details. Branch on `code`, a stable machine-readable reason.",
        "required": ["type", "title", "status", "detail", "code"],
        "properties": {
            "type": {"type": "string", "format": "uri", "description": "https://nbvh.dev/problems/<code, lower case>"},
            "title": {"type": "string", "description": "the status, for a person"},
            "status": {"type": "integer", "minimum": 400, "maximum": 599},
            "detail": {"type": "string", "description": "what exactly is wrong, for a person"},
            "code": {"type": "string", "enum": list(ERROR_CODES), "description": described},
            "invalid_params": {
                "type": "array",
                "description": "for 400: the offending fields",
                "items": {
                    "type": "object",
                    "required": ["name", "reason"],
                    "properties": {"name": {"type": "string"}, "reason": {"type": "string"}},
                },
            },
        },
    }
