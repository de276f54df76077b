"""The REST face of the service (FastAPI), for DCC tools and scripts that speak HTTP.

JSON bodies are the proto3 JSON mapping of the nbvh.v1 messages with their proto field names (snake_case);
camelCase is accepted on input too. Errors are RFC 9457 problem+json with the stable ``code`` and, for bad
requests, the offending fields in ``invalid_params``.
"""

from __future__ import annotations

import asyncio
import json
import math
from collections.abc import AsyncIterator, Sequence
from typing import Any

from fastapi import Depends, FastAPI, Request
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse, Response, StreamingResponse
from google.protobuf import json_format
from google.protobuf.message import Message
from starlette.convertors import Convertor, register_url_convertor
from starlette.datastructures import UploadFile
from starlette.exceptions import HTTPException
from starlette.requests import ClientDisconnect
from starlette.routing import Match

from nbvh.proto import scene_mode
from nbvh.proto.nbvh.v1 import service_pb2 as pb
from nbvh.server.auth import Authenticator, Unauthenticated
from nbvh.server.console_app import mount_console
from nbvh.server.core import ServiceCore, ServiceError, invalid
from nbvh.server.openapi_doc import (
    CREATE_PARAMS,
    DELIVERY_PARAMS,
    EVENT_PARAMS,
    JOB_ID,
    LIST_PARAMS,
    MULTIPART_ROOT_FILE_CHARS,
    MULTIPART_SPEC_CHARS,
    RANGE,
    REPORT_IMAGE,
    WEBHOOK_BODY_BYTES,
    WEBHOOK_ID,
    complete_document,
    read_params,
)
from nbvh.server.openapi_errors import HTTP_STATUS
from nbvh.server.rate_limit import RateLimiter
from nbvh.server.webhook_api import WebhookApi


class _JobId(Convertor):
    """A path segment that must be a job id: a malformed one matches no route (404), and ``/v1/jobs/{id}:cancel``
    cannot be taken for ``/v1/jobs/{id}`` with an id ending in ":cancel" (which would answer 404, not 405)."""

    regex = JOB_ID

    def convert(self, value: str) -> str:
        return value

    def to_string(self, value: str) -> str:
        return value


class _ReportImage(_JobId):
    regex = REPORT_IMAGE


class _WebhookId(_JobId):
    regex = WEBHOOK_ID


register_url_convertor("nbvh_job_id", _JobId())
register_url_convertor("nbvh_report_image", _ReportImage())
register_url_convertor("nbvh_webhook_id", _WebhookId())
W = "{webhook_id:nbvh_webhook_id}"
J = "{job_id:nbvh_job_id}"

PROBLEM_TYPE = "https://nbvh.dev/problems/"
UPLOAD_READ = 1 << 20
MULTIPART_SLACK = 64 << 10
"""Multipart framing and form fields around the file part."""


def to_json(message: Message) -> dict[str, Any]:
    return json_format.MessageToDict(message, preserving_proto_field_name=True)


def problem(
    status: int,
    title: str,
    detail: str,
    code: str,
    fields: Sequence[tuple[str, str]] = (),
    headers: dict[str, str] | None = None,
) -> JSONResponse:
    body: dict[str, Any] = {
        "type": PROBLEM_TYPE + code.lower(),
        "title": title,
        "status": status,
        "detail": detail,
        "code": code,
    }
    if fields:
        body["invalid_params"] = [{"name": f, "reason": r} for f, r in fields]
    return JSONResponse(body, status_code=status, media_type="application/problem+json", headers=headers)


def _parse_spec(raw: str | None) -> pb.JobSpec:
    spec = pb.JobSpec()
    if raw:
        try:
            json_format.Parse(raw, spec)
        except json_format.ParseError as exc:
            raise invalid(f"spec is not a valid JobSpec JSON object: {exc}", "INVALID_SPEC", "spec") from None
    return spec


async def _read_message(request: Request, message: Message) -> Message:
    """The request's JSON body as ``message`` (proto3 JSON, snake_case or camelCase), at most 16 KiB."""
    body = b""
    async for chunk in request.stream():
        body += chunk
        if len(body) > WEBHOOK_BODY_BYTES:
            raise invalid(f"the body holds at most {WEBHOOK_BODY_BYTES} bytes", "BAD_BODY", "body")
    try:
        json_format.Parse(body.decode("utf-8") or "{}", message)
    except (json_format.ParseError, UnicodeDecodeError) as exc:
        raise invalid(f"the body is not a {message.DESCRIPTOR.name} in JSON: {exc}", "BAD_BODY", "body") from None
    return message


def build_rest_app(
    core: ServiceCore,
    auth: Authenticator,
    limiter: RateLimiter | None = None,
    webhooks: WebhookApi | None = None,
) -> FastAPI:
    if webhooks is None:  # an app built without the server's (tests): subscriptions work, nothing sends
        from nbvh.server.store.webhooks import WebhookStore

        webhooks = WebhookApi(WebhookStore(core.store), core.config)

    async def rate_limit(request: Request) -> None:
        """Every /v1 call takes a token from its caller's call bucket, a submission one from its submission
        bucket too (``rate_limit.py``), before the handler runs (so before an upload's first byte is read). The
        tenant found here is kept for the handler."""
        if limiter is None or not limiter.enabled or not request.url.path.startswith("/v1/"):
            return
        who, token = auth.caller(request.headers.get("authorization"))
        request.state.nbvh_tenant = who
        route = getattr(request.scope.get("route"), "path", "")
        await limiter.admit(who, "rest", submission=request.method == "POST" and route == "/v1/jobs", token=token)

    app = FastAPI(
        title="nbvh compression service",
        version="v1",
        description="Submit a 3D asset, follow the training, download the N-BVH bundle. "
        "The same service is served over gRPC (nbvh.v1.CompressionService).",
        generate_unique_id_function=lambda route: route.name,  # stable operationIds, which the links name
        dependencies=[Depends(rate_limit)],
    )

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            document = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
            app.openapi_schema = complete_document(document)
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]

    @app.exception_handler(HTTPException)
    async def http_error(request: Request, exc: HTTPException) -> JSONResponse:
        """Routing's own refusals (no such path, a method the path lacks) as problem+json."""
        if exc.status_code == 405:
            # Starlette names only the first route that matched the path; the resource has them all.
            methods = sorted(
                {
                    m
                    for r in app.router.routes
                    if r.matches(request.scope)[0] == Match.PARTIAL
                    for m in getattr(r, "methods", None) or ()
                }
            )
            detail = f"{request.method} is not allowed here; use {', '.join(methods)}"
            return problem(
                405, "Method not allowed", detail, "METHOD_NOT_ALLOWED", headers={"Allow": ", ".join(methods)}
            )
        if exc.status_code == 404:
            return problem(404, "Not found", f"no resource at {request.url.path}", "NOT_FOUND")
        return problem(
            exc.status_code, "Bad request", str(exc.detail), "BAD_PARAMETER", headers=dict(exc.headers or {})
        )

    @app.exception_handler(Exception)
    async def internal(_request: Request, exc: Exception) -> JSONResponse:
        return problem(500, "Internal", "internal error; the server log has the details", "INTERNAL")

    @app.exception_handler(ServiceError)
    async def service_error(_request: Request, exc: ServiceError) -> JSONResponse:
        status = HTTP_STATUS.get(exc.status, 500)
        return problem(
            status,
            exc.status.replace("_", " ").capitalize(),
            exc.message,
            exc.reason or exc.status,
            exc.field_violations,
            headers={"Retry-After": str(max(1, math.ceil(exc.retry_after_s)))} if exc.retry_after_s > 0 else None,
        )

    @app.exception_handler(Unauthenticated)
    async def unauthenticated(_request: Request, exc: Unauthenticated) -> JSONResponse:
        return problem(
            401, "Unauthenticated", str(exc), "UNAUTHENTICATED", headers={"WWW-Authenticate": 'Bearer realm="nbvh"'}
        )

    @app.middleware("http")
    async def count_requests(request: Request, call_next):
        response = await call_next(request)
        route = getattr(request.scope.get("route"), "path_format", "unmatched")
        core.metrics.requests.labels(
            surface="rest", method=f"{request.method} {route}", code=str(response.status_code)
        ).inc()
        return response

    def tenant(request: Request) -> str:
        known = getattr(request.state, "nbvh_tenant", None)  # authenticated already by the rate limit
        return known if known is not None else auth.tenant_for(request.headers.get("authorization"))

    @app.post(
        "/v1/jobs",
        status_code=201,
        summary="Create a job by uploading an asset",
        description="Either multipart/form-data with a `file` part (plus optional `spec` JSON and "
        "`root_file` fields), or the raw asset bytes as the body with `filename` (and optional "
        "`root_file`, `spec` JSON, `sha256`) as query parameters. The bytes are streamed to disk. "
        "An `Idempotency-Key` header (up to 128 of A-Z a-z 0-9 . _ : -) makes a retry safe: the "
        "same key with the same bytes and spec answers the job the first request created.",
    )
    async def create_job(request: Request) -> JSONResponse:
        who = tenant(request)
        try:
            params = read_params(CREATE_PARAMS, request.query_params, request.headers)
        except ServiceError as exc:  # every refused upload is counted under its reason, as the core's are
            core.metrics.rejected.labels(code=exc.reason).inc()
            raise
        filename, root_file, spec, sha256 = (params[k] for k in ("filename", "root_file", "spec", "sha256"))
        content_type = request.headers.get("content-type", "")
        length = request.headers.get("content-length")
        # Refuse before reading a byte when the body announces more than the limit (multipart parsing would
        # otherwise spool the whole body to a temporary file first).
        if length and length.isdigit() and int(length) > core.config.max_upload_bytes + MULTIPART_SLACK:
            core.metrics.rejected.labels(code="UPLOAD_TOO_LARGE").inc()
            raise invalid(
                f"upload of {length} bytes exceeds this server's limit of {core.config.max_upload_bytes} bytes",
                "UPLOAD_TOO_LARGE",
                "asset",
            )
        try:
            return await _create(request, who, content_type, length, filename, root_file, spec, sha256)
        except ClientDisconnect:  # not a refusal: nobody is left to read the answer
            return problem(
                400, "Bad request", "the client closed the connection before the upload ended", "CLIENT_DISCONNECTED"
            )

    async def _create(
        request: Request,
        who: str,
        content_type: str,
        length: str | None,
        filename: str,
        root_file: str,
        spec: str,
        sha256: str,
    ) -> JSONResponse:
        if content_type.startswith("multipart/form-data"):
            form = await request.form(max_files=1, max_fields=8)
            upload = form.get("file")
            if not isinstance(upload, UploadFile):
                raise invalid("multipart upload needs a 'file' part", "MISSING_FILE", "file")
            for part, limit in (("spec", MULTIPART_SPEC_CHARS), ("root_file", MULTIPART_ROOT_FILE_CHARS)):
                if len(str(form.get(part) or "")) > limit:
                    raise ServiceError(
                        "INVALID_ARGUMENT",
                        f"the {part} part holds at most {limit} characters",
                        "BAD_PARAMETER",
                        [(part, f"at most {limit} characters")],
                    )
            header = pb.UploadHeader(
                spec=_parse_spec(str(form.get("spec") or spec)),
                filename=filename or upload.filename or "",
                root_file=str(form.get("root_file") or root_file),
                sha256=str(form.get("sha256") or sha256),
            )
            chunks = _read_upload(upload)
        else:
            header = pb.UploadHeader(
                spec=_parse_spec(spec),
                filename=filename,
                root_file=root_file,
                sha256=sha256,
                size=int(length) if length and length.isdigit() else 0,
            )
            chunks = request.stream()
        # The Idempotency-Key header (IETF httpapi draft) is the REST spelling of UploadHeader.request_id.
        header.request_id = read_params(CREATE_PARAMS, request.query_params, request.headers)["idempotency_key"]
        job = await core.create_job(who, header, chunks)
        return JSONResponse(to_json(job), status_code=201, headers={"Location": f"/v1/jobs/{job.id}"})

    @app.get("/v1/jobs", summary="List jobs, newest first")
    async def list_jobs(request: Request) -> dict:
        who = tenant(request)
        params = read_params(LIST_PARAMS, request.query_params, request.headers)
        jobs, token = core.list_jobs(who, params["page_size"], params["page_token"], params["filter"])
        return to_json(pb.ListJobsResponse(jobs=jobs, next_page_token=token))

    @app.get(f"/v1/jobs/{J}", summary="Get a job")
    async def get_job(request: Request, job_id: str) -> dict:
        return to_json(core.get_job(tenant(request), job_id))

    @app.get(
        f"/v1/jobs/{J}/events",
        summary="Job events as server-sent events",
        description="Replays the job's events (after `after`, or the Last-Event-ID header) and streams new "
        "ones until the job ends. Each event's `id` is its sequence number.",
    )
    async def events(request: Request, job_id: str) -> StreamingResponse:
        who = tenant(request)
        params = read_params(EVENT_PARAMS, request.query_params, request.headers)
        start = params["last_event_id"] if params["last_event_id"] != "" else params["after"]
        core.get_job(who, job_id)  # 404 before the stream starts

        async def stream() -> AsyncIterator[bytes]:
            async for event in core.watch(who, job_id, start):
                name = pb.EventType.Name(event.type).removeprefix("EVENT_").lower()
                data = json.dumps(to_json(event), separators=(",", ":"))
                yield f"id: {event.sequence}\nevent: {name}\ndata: {data}\n\n".encode()

        return StreamingResponse(
            stream(), media_type="text/event-stream", headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"}
        )

    @app.post(f"/v1/jobs/{J}:cancel", summary="Cancel a queued or running job")
    async def cancel(request: Request, job_id: str) -> dict:
        return to_json(await core.cancel(tenant(request), job_id))

    @app.delete(f"/v1/jobs/{J}", summary="Delete a job and its bundle")
    async def delete(request: Request, job_id: str) -> dict:
        await core.delete(tenant(request), job_id)
        return {"id": job_id}

    @app.get(f"/v1/jobs/{J}/bundle", summary="Download the bundle (supports Range)")
    async def bundle(request: Request, job_id: str) -> Response:
        who = tenant(request)
        info = core.bundle_info(who, job_id)
        headers = {
            "Accept-Ranges": "bytes",
            "ETag": f'"{info.sha256}"',
            "X-Nbvh-Sha256": info.sha256,
            "Content-Disposition": f'attachment; filename="{scene_mode.result_filename(job_id, info)}"',
        }
        span = _parse_range(read_params((RANGE,), request.query_params, request.headers)["range"], info.size)
        if span is None:
            headers["Content-Length"] = str(info.size)
            return StreamingResponse(
                core.read_bundle(who, job_id), media_type="application/octet-stream", headers=headers
            )
        start, end = span
        headers["Content-Range"] = f"bytes {start}-{end - 1}/{info.size}"
        headers["Content-Length"] = str(end - start)
        return StreamingResponse(
            core.read_bundle(who, job_id, start, end),
            status_code=206,
            media_type="application/octet-stream",
            headers=headers,
        )

    @app.get(
        f"/v1/jobs/{J}/bundle:url",
        summary="A presigned URL to fetch the bundle from object storage",
        description="With an S3 blob store: a time-limited URL that downloads the bundle straight from the "
        "store (no traffic through this server). Without one: 409 PRESIGN_UNAVAILABLE; use "
        "/bundle.",
    )
    async def bundle_url(request: Request, job_id: str) -> dict:
        who = tenant(request)
        info = core.bundle_info(who, job_id)
        url = await asyncio.to_thread(core.download_url, who, job_id)
        if url is None:
            raise ServiceError(
                "FAILED_PRECONDITION",
                f"this server keeps bundles on local disk; download them from /v1/jobs/{job_id}/bundle",
                "PRESIGN_UNAVAILABLE",
            )
        return {"url": url, "expires_in": core.config.presign_expiry_s, "sha256": info.sha256, "size": info.size}

    @app.get(f"/v1/jobs/{J}/report", summary="Metrics of a finished job, with links to its images")
    async def report(request: Request, job_id: str) -> dict:
        who = tenant(request)
        job = core.get_job(who, job_id)
        if job.state != pb.SUCCEEDED:  # the job exists, in a state without a report: as for its bundle, not a 404
            raise ServiceError(
                "FAILED_PRECONDITION",
                f"job {job_id} is {pb.JobState.Name(job.state)}; reports exist for succeeded jobs",
                "REPORT_NOT_READY",
            )
        stored = core.report(who, job_id, with_images=False)  # names and links only: the images are fetched one by one
        return {
            "job_id": job_id,
            "metrics": json.loads(stored.metrics_json),
            "images": [
                {"name": n, "media_type": t, "url": f"/v1/jobs/{job_id}/report/{n}"} for n, t, _ in stored.images
            ],
        }

    @app.get(f"/v1/jobs/{J}/report/{{name:nbvh_report_image}}", summary="One image of a job's report")
    async def report_image(request: Request, job_id: str, name: str) -> Response:
        found = core.report_image(tenant(request), job_id, name)
        if found is None:
            raise ServiceError("NOT_FOUND", f"job {job_id} has no report image {name!r}", "REPORT_NOT_FOUND")
        return Response(found[1], media_type=found[0])

    @app.post(
        "/v1/webhooks",
        status_code=201,
        summary="Subscribe a URL to this tenant's job events",
        description="Each event of the chosen types (default job.succeeded, job.failed, job.cancelled) is POSTed "
        "to the URL, signed the Standard Webhooks way with the secret this answers (once), and retried with "
        "backoff until it answers 2xx. URLs whose host is not public are refused unless the server allows them.",
    )
    async def create_webhook(request: Request) -> JSONResponse:
        who = tenant(request)
        wanted = await _read_message(request, pb.CreateWebhookRequest())
        assert isinstance(wanted, pb.CreateWebhookRequest)
        made = await webhooks.create(who, wanted)
        return JSONResponse(to_json(made), status_code=201, headers={"Location": f"/v1/webhooks/{made.webhook.id}"})

    @app.get("/v1/webhooks", summary="List this tenant's webhooks (never their secrets)")
    async def list_webhooks(request: Request) -> dict:
        return to_json(await webhooks.list(tenant(request)))

    @app.delete(f"/v1/webhooks/{W}", summary="Remove a webhook and its delivery log")
    async def delete_webhook(request: Request, webhook_id: str) -> dict:
        return to_json(await webhooks.delete(tenant(request), webhook_id))

    @app.get(f"/v1/webhooks/{W}/deliveries", summary="A webhook's deliveries, newest first, with every attempt")
    async def webhook_deliveries(request: Request, webhook_id: str) -> dict:
        who = tenant(request)
        params = read_params(DELIVERY_PARAMS, request.query_params, request.headers)
        wanted = pb.ListWebhookDeliveriesRequest(webhook_id=webhook_id, page_size=min(params["page_size"], 2**32 - 1))
        return to_json(await webhooks.deliveries(who, wanted))

    @app.get("/healthz", include_in_schema=False)
    async def healthz() -> dict:
        return {"status": "ok"}

    @app.get("/readyz", include_in_schema=False)
    async def readyz() -> JSONResponse:
        ready = core.ready()
        return JSONResponse({"status": "ready" if ready else "not ready"}, status_code=200 if ready else 503)

    @app.get("/metrics", include_in_schema=False)
    async def metrics() -> Response:
        return Response(core.metrics.exposition(), media_type="text/plain; version=0.0.4")

    mount_console(app, auth)  # /ui (the web console) and /v1/whoami: docs/console.md
    return app


async def _read_upload(upload: UploadFile) -> AsyncIterator[bytes]:
    while data := await upload.read(UPLOAD_READ):
        yield data


def _parse_range(header: str | None, size: int) -> tuple[int, int] | None:
    """One "bytes=a-b" / "bytes=a-" / "bytes=-n" range as [start, end); None for no (or an ignorable) header."""
    if not header:
        return None
    unit, _, spec = header.partition("=")
    if unit.strip() != "bytes" or "," in spec:
        return None  # multi-range: serve the whole file, as RFC 9110 allows
    first, _, last = spec.strip().partition("-")
    try:
        if first == "":
            start, end = max(0, size - int(last)), size
        else:
            start = int(first)
            end = min(size, int(last) + 1) if last else size
    except ValueError:
        return None
    if start >= size or start >= end:
        raise ServiceError("OUT_OF_RANGE", f"range {header!r} is outside the bundle's {size} bytes", "BAD_RANGE")
    return start, end
