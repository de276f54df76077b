"""The REST face's parameters and responses, declared once: the handlers read their query parameters and headers
through :func:`read_params` with these declarations, and :func:`complete_document` writes the same
declarations (with the proto-derived bodies of :mod:`openapi_schema` and the problem schema of
:mod:`openapi_errors`) into FastAPI's generated OpenAPI document, so what is documented is what is checked."""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Any

from nbvh.proto.nbvh.v1 import service_pb2 as pb
from nbvh.server.core import MAX_PAGE_SIZE, SEQUENCE_MAX, ServiceError
from nbvh.server.openapi_errors import problem_schema
from nbvh.server.openapi_schema import REF, message_schemas

Schema = dict[str, Any]
JOB_ID = "[0-9a-f]{23}"
"""``store.jobs.new_job_id``: 11 hex digits of milliseconds, 12 random ones."""
UINT64_MAX = 2**64 - 1
MULTIPART_SPEC_CHARS = 65536
MULTIPART_ROOT_FILE_CHARS = 4096


@dataclass(frozen=True)
class Param:
    """One query parameter or header of an operation."""

    name: str
    where: str  # "query" or "header"
    schema: Schema
    description: str
    required: bool = False
    reason: str = "BAD_PARAMETER"
    """The code of a refusal: the one the service core gives the same mistake, where it checks it too."""
    core_checks: bool = False
    """The service core checks the value itself (UploadHeader fields, for gRPC too): the schema documents its
    rule, and the core refuses with its own code and message (and counts the refusal)."""

    def parse(self, raw: str) -> Any:
        """The value of ``raw``, or raise BAD_PARAMETER when the schema refuses it."""
        kind = self.schema.get("type", "string")
        if kind == "integer":
            if not re.fullmatch(r"[0-9]{1,20}", raw):
                raise self._refused("a non-negative decimal integer")
            value = int(raw)
            if value > self.schema.get("maximum", UINT64_MAX):
                raise self._refused(f"at most {self.schema.get('maximum', UINT64_MAX)}")
            return value
        if len(raw) > self.schema.get("maxLength", 1 << 16):
            raise self._refused(f"at most {self.schema['maxLength']} characters")
        if self.core_checks:
            return raw
        pattern = self.schema.get("pattern")
        # Python's $ also matches before a final newline, ECMA-262's (the document's dialect) does not.
        if pattern and not re.search(pattern.removesuffix("$") + r"\Z" if pattern.endswith("$") else pattern, raw):
            raise self._refused(f"matching {pattern}")
        return raw

    def _refused(self, what: str) -> ServiceError:
        message = f"{self.where} parameter {self.name!r} must be {what}"
        return ServiceError("INVALID_ARGUMENT", message, self.reason, [(self.name, message)])

    def document(self) -> Schema:
        return {
            "name": self.name,
            "in": self.where,
            "required": self.required,
            "description": self.description,
            "schema": self.schema,
        }


def read_params(params: tuple[Param, ...], query: Any, headers: Any) -> dict[str, Any]:
    """Each declared parameter's value (its default, "" or 0, when absent); a repeated one is refused, since which
    of its values to take would be a guess."""
    values: dict[str, Any] = {}
    for p in params:
        found = query.getlist(p.name) if p.where == "query" else headers.getlist(p.name)
        if len(found) > 1:
            raise p._refused("given once")
        values[p.name.lower().replace("-", "_")] = p.parse(found[0]) if found else p.schema.get("default", "")
    return values


def _json_string(ref: str, description: str, limit: int) -> Schema:
    # A JSON text inside a string: its schema is an annotation (OpenAPI 3.1 contentSchema).
    return {
        "type": "string",
        "maxLength": limit,
        "contentMediaType": "application/json",
        "contentSchema": {"$ref": REF + ref},
        "description": description,
    }


FILENAME = Param(
    "filename",
    "query",
    {"type": "string", "pattern": r"^(?!\.\.?$)[^/\\]+$", "maxLength": 200},
    "raw upload: the asset's file name; its extension says what it is (.glb, .usdz, .zip, ...)",
    core_checks=True,
)
# The query's limits keep a request's head under the HTTP server's 16 KiB (h11) even when every character takes
# 12 bytes percent-encoded: a longer head is refused before the API sees it. Longer specs go in a multipart part.
ROOT_FILE = Param("root_file", "query", {"type": "string", "maxLength": 256}, "for a .zip: the asset file inside it")
SPEC = Param(
    "spec",
    "query",
    _json_string("JobSpec", "the JobSpec as JSON", 768),
    "the JobSpec as JSON (proto3 JSON); a longer one goes in the multipart `spec` part",
)
SHA256 = Param(
    "sha256",
    "query",
    {"type": "string", "pattern": "^[0-9a-f]{64}$"},
    "the upload's sha256, checked",
    core_checks=True,
)
IDEMPOTENCY_KEY = Param(
    "Idempotency-Key",
    "header",
    {"type": "string", "pattern": r"^[A-Za-z0-9._:-]{1,128}$"},
    "names the submission: a retry with the same key, bytes and spec answers the first one's job",
    core_checks=True,
)
CREATE_PARAMS = (FILENAME, ROOT_FILE, SPEC, SHA256, IDEMPOTENCY_KEY)
_STATES = "|".join(n for n in pb.JobState.keys() if n != "JOB_STATE_UNSPECIFIED")
# Python's \s (and str.split) also takes \x1c-\x1f and \x85, ECMA-262's also \ufeff: leave out all, so that both
# regex dialects (the server's and a client's) accept the same terms.
_NOT_SPACE = r"[^\s\x1c-\x1f\x85\ufeff"
_TERM = rf"(state=({_STATES})(,({_STATES}))*|label\.{_NOT_SPACE}=]+={_NOT_SPACE}]+)"
LIST_PARAMS = (
    Param(
        "page_size",
        "query",
        {"type": "integer", "minimum": 0, "maximum": 2**32 - 1, "default": 0},
        f"jobs per page: 0 means 50, more than {MAX_PAGE_SIZE} means {MAX_PAGE_SIZE}",
    ),
    Param(
        "page_token",
        "query",
        {"type": "string", "format": "nbvh-page-token", "maxLength": 1024},
        "next_page_token of the previous page",
    ),
    Param(
        "filter",
        "query",
        {
            "type": "string",
            "maxLength": 4096,
            "pattern": rf"^ *({_TERM}( +{_TERM})*)? *$",
        },
        "space-separated terms that must all hold: state=RUNNING,QUEUED label.shot=sq010",
        reason="BAD_FILTER",
    ),
)
EVENT_PARAMS = (
    Param(
        "after",
        "query",
        {"type": "integer", "minimum": 0, "maximum": SEQUENCE_MAX, "default": 0},
        "only events with a larger sequence",
    ),
    Param(
        "Last-Event-ID",
        "header",
        {"type": "integer", "minimum": 0, "maximum": SEQUENCE_MAX},
        "as `after`: the id of the last event seen (SSE reconnection)",
    ),
)
RANGE = Param("Range", "header", {"type": "string", "maxLength": 256}, "one byte range (bytes=a-b, a-, -n)")
REPORT_IMAGE = "[A-Za-z0-9._-]{1,128}"
WEBHOOK_ID = "[0-9a-f]{12}"
"""``store.webhooks``: 12 random hex digits."""
WEBHOOK_BODY_BYTES = 16 << 10
DELIVERY_PARAMS = (
    Param(
        "page_size",
        "query",
        {"type": "integer", "minimum": 0, "maximum": 2**32 - 1, "default": 0},
        f"deliveries, newest first: 0 means 50, more than {MAX_PAGE_SIZE} means {MAX_PAGE_SIZE}",
    ),
)


@dataclass(frozen=True)
class Operation:
    """What the document says of one route beyond FastAPI's own summary and description."""

    params: tuple[Param, ...] = ()
    body: Schema | None = None
    ok: dict[int, Schema] = field(default_factory=dict)
    """Success status -> response object."""
    errors: tuple[int, ...] = (401, 404, 429, 500)
    """Error statuses; 429 on every operation (the tenant's rate limits, rate_limit.py)."""
    path_params: dict[str, str] = field(default_factory=lambda: {"job_id": JOB_ID})


def _json(ref: str, description: str, **extra: Any) -> Schema:
    return {"description": description, "content": {"application/json": {"schema": {"$ref": REF + ref}}}, **extra}


_JOB_LINKS = {
    name: {"operationId": op, "parameters": {"job_id": "$response.body#/id"}}
    for name, op in (
        ("GetJob", "get_job"),
        ("JobEvents", "events"),
        ("CancelJob", "cancel"),
        ("DeleteJob", "delete"),
        ("DownloadBundle", "bundle"),
        ("BundleUrl", "bundle_url"),
        ("GetReport", "report"),
    )
}
_BUNDLE_HEADERS = {
    "Accept-Ranges": {"schema": {"type": "string", "enum": ["bytes"]}},
    "ETag": {"schema": {"type": "string"}, "description": 'the bundle\'s sha256, quoted ("...")'},
    "X-Nbvh-Sha256": {"schema": {"type": "string", "pattern": "^[0-9a-f]{64}$"}},
    "Content-Length": {"schema": {"type": "integer"}},
}
_BINARY = {"schema": {"type": "string", "format": "binary"}}

OPERATIONS: dict[tuple[str, str], Operation] = {
    ("/v1/jobs", "post"): Operation(
        CREATE_PARAMS,
        body={
            "required": True,
            "content": {
                "application/octet-stream": _BINARY,
                "multipart/form-data": {
                    "schema": {
                        "type": "object",
                        "required": ["file"],
                        "properties": {
                            "file": {"type": "string", "format": "binary", "description": "the asset"},
                            "spec": _json_string("JobSpec", "the JobSpec as JSON", MULTIPART_SPEC_CHARS),
                            "root_file": {"type": "string", "maxLength": MULTIPART_ROOT_FILE_CHARS},
                        },
                    },
                },
            },
        },
        ok={
            201: _json(
                "Job",
                "the job, QUEUED (or SUCCEEDED, cached)",
                links=_JOB_LINKS,
                headers={"Location": {"schema": {"type": "string"}}},
            )
        },
        errors=(400, 401, 409, 429, 500, 503),
        path_params={},
    ),
    ("/v1/jobs", "get"): Operation(
        LIST_PARAMS, ok={200: _json("ListJobsResponse", "a page of jobs")}, errors=(400, 401, 429, 500), path_params={}
    ),
    ("/v1/jobs/{job_id}", "get"): Operation(ok={200: _json("Job", "the job")}),
    ("/v1/jobs/{job_id}", "delete"): Operation(ok={200: _json("DeleteJobResponse", "deleted")}),
    ("/v1/jobs/{job_id}:cancel", "post"): Operation(
        ok={200: _json("Job", "the job, CANCELLED")}, errors=(401, 404, 409, 429, 500)
    ),
    ("/v1/jobs/{job_id}/events", "get"): Operation(
        EVENT_PARAMS,
        ok={
            200: {
                "description": "server-sent events until the job ends: `id:` the sequence, `event:` the type in lower "
                "case without EVENT_ (queued, stage, progress, done, failed, cancelled, retry), `data:` a JobEvent",
                "content": {
                    "text/event-stream": {
                        "itemSchema": {
                            "type": "object",
                            "properties": {
                                "id": {"type": "string"},
                                "event": {"type": "string"},
                                "data": {
                                    "type": "string",
                                    "contentMediaType": "application/json",
                                    "contentSchema": {"$ref": REF + "JobEvent"},
                                },
                            },
                        },
                    }
                },
            }
        },
        errors=(400, 401, 404, 429, 500),
    ),
    ("/v1/jobs/{job_id}/bundle", "get"): Operation(
        (RANGE,),
        ok={
            200: {
                "description": "the whole bundle",
                "headers": _BUNDLE_HEADERS,
                "content": {"application/octet-stream": _BINARY},
            },
            206: {
                "description": "the requested range",
                "headers": {**_BUNDLE_HEADERS, "Content-Range": {"schema": {"type": "string"}}},
                "content": {"application/octet-stream": _BINARY},
            },
        },
        errors=(401, 404, 409, 416, 429, 500),
    ),
    ("/v1/jobs/{job_id}/bundle:url", "get"): Operation(
        ok={200: _json("BundleUrl", "a presigned URL")}, errors=(401, 404, 409, 429, 500)
    ),
    ("/v1/jobs/{job_id}/report", "get"): Operation(
        ok={200: _json("ReportBody", "the report")}, errors=(401, 404, 409, 429, 500)
    ),
    ("/v1/webhooks", "post"): Operation(
        body={
            "required": True,
            "content": {"application/json": {"schema": {"$ref": REF + "CreateWebhookRequest"}}},
        },
        ok={
            201: _json(
                "CreateWebhookResponse",
                "the webhook and its signing secret (shown this once)",
                headers={"Location": {"schema": {"type": "string"}}},
            )
        },
        errors=(400, 401, 429, 500),
        path_params={},
    ),
    ("/v1/webhooks", "get"): Operation(
        ok={200: _json("ListWebhooksResponse", "the tenant's webhooks, oldest first")},
        errors=(401, 429, 500),
        path_params={},
    ),
    ("/v1/webhooks/{webhook_id}", "delete"): Operation(
        ok={200: _json("DeleteWebhookResponse", "removed, with its delivery log")},
        path_params={"webhook_id": WEBHOOK_ID},
    ),
    ("/v1/webhooks/{webhook_id}/deliveries", "get"): Operation(
        DELIVERY_PARAMS,
        ok={200: _json("ListWebhookDeliveriesResponse", "the webhook's deliveries, newest first")},
        errors=(400, 401, 404, 429, 500),
        path_params={"webhook_id": WEBHOOK_ID},
    ),
    ("/v1/whoami", "get"): Operation(
        ok={200: _json("Whoami", "the tenant of the caller's token")}, errors=(401, 429, 500), path_params={}
    ),
    ("/v1/jobs/{job_id}/report/{name}", "get"): Operation(
        ok={200: {"description": "the image", "content": {"image/png": _BINARY}}},
        path_params={"job_id": JOB_ID, "name": REPORT_IMAGE},
    ),
}

REST_BODIES: dict[str, Schema] = {
    "DeleteJobResponse": {"type": "object", "required": ["id"], "properties": {"id": {"type": "string"}}},
    "BundleUrl": {
        "type": "object",
        "required": ["url", "expires_in", "sha256", "size"],
        "properties": {
            "url": {"type": "string", "format": "uri"},
            "expires_in": {"type": "number", "description": "seconds"},
            "sha256": {"type": "string"},
            "size": {"type": "string", "format": "uint64", "pattern": "^[0-9]+$"},
        },
    },
    "Whoami": {
        "type": "object",
        "required": ["tenant", "open_mode"],
        "properties": {
            "tenant": {"type": "string"},
            "open_mode": {"type": "boolean", "description": "the server takes calls without a token (loopback only)"},
        },
    },
    "ReportBody": {
        "type": "object",
        "required": ["job_id", "metrics", "images"],
        "properties": {
            "job_id": {"type": "string"},
            "metrics": {
                "type": "object",
                "description": "metrics.json: the compression summary, or a dry run's import report",
            },
            "images": {
                "type": "array",
                "items": {
                    "type": "object",
                    "required": ["name", "media_type", "url"],
                    "properties": {
                        "name": {"type": "string"},
                        "media_type": {"type": "string"},
                        "url": {"type": "string"},
                    },
                },
            },
        },
    },
}
"""REST bodies that are not proto messages."""


def _problem(status: int) -> Schema:
    if status == 400:
        return {
            "description": "problem+json; or text/plain from the HTTP server itself, for a request it cannot parse",
            "content": {
                "application/problem+json": {"schema": {"$ref": REF + "Problem"}},
                "text/plain": {"schema": {"type": "string"}},
            },
        }
    if status == 429:
        return {
            "description": "problem+json: TOO_MANY_REQUESTS or TOO_MANY_SUBMISSIONS (a rate limit; Retry-After says "
            "when to retry), or TOO_MANY_ACTIVE_JOBS (no Retry-After: it depends on jobs ending)",
            "headers": {
                "Retry-After": {
                    "description": "seconds until the rate limit lets the call through",
                    "schema": {"type": "integer", "minimum": 1},
                }
            },
            "content": {"application/problem+json": {"schema": {"$ref": REF + "Problem"}}},
        }
    return {
        "description": f"problem+json ({status})",
        "content": {"application/problem+json": {"schema": {"$ref": REF + "Problem"}}},
    }


def _limit_webhook_request(schema: Schema) -> None:
    """What ``webhook_api`` checks of a CreateWebhookRequest, beyond the message's shape."""
    from nbvh.proto.webhooks import EVENT_TYPES
    from nbvh.server.webhook_api import MAX_DESCRIPTION_CHARS, MAX_URL_CHARS

    fields = schema["properties"]
    fields["url"].update(
        {"format": "uri", "pattern": "^https?://", "maxLength": MAX_URL_CHARS, "description": "http(s), public host"}
    )
    fields["events"]["items"] = {"type": "string", "enum": sorted(set(EVENT_TYPES.values()))}
    fields["description"]["maxLength"] = MAX_DESCRIPTION_CHARS


def complete_document(document: Schema) -> Schema:
    """FastAPI's document with the declared parameters, bodies, responses, schemas and security filled in."""
    schemas = message_schemas(
        pb.Job.DESCRIPTOR,
        pb.JobEvent.DESCRIPTOR,
        pb.ListJobsResponse.DESCRIPTOR,
        pb.CreateWebhookRequest.DESCRIPTOR,
        pb.CreateWebhookResponse.DESCRIPTOR,
        pb.ListWebhooksResponse.DESCRIPTOR,
        pb.DeleteWebhookResponse.DESCRIPTOR,
        pb.ListWebhookDeliveriesResponse.DESCRIPTOR,
    )
    _limit_webhook_request(schemas["CreateWebhookRequest"])
    components = document.setdefault("components", {})
    components["schemas"] = {**schemas, **REST_BODIES, "Problem": problem_schema()}
    components["securitySchemes"] = {
        "bearerAuth": {"type": "http", "scheme": "bearer", "description": "nbvh_... API token"}
    }
    document["security"] = [{"bearerAuth": []}]
    for (path, method), op in OPERATIONS.items():
        entry = document["paths"][path][method]
        entry["parameters"] = [
            {"name": n, "in": "path", "required": True, "schema": {"type": "string", "pattern": f"^{p}$"}}
            for n, p in op.path_params.items()
        ] + [p.document() for p in op.params]
        if op.body is not None:
            entry["requestBody"] = op.body
        else:
            entry.pop("requestBody", None)
        entry["responses"] = {str(s): r for s, r in op.ok.items()} | {str(s): _problem(s) for s in op.errors}
    return document
