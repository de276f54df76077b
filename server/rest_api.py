"""The REST face of the service (FastAPI), for DCC tools and scripts that speak HTTP.

JSON bodies are the proto3 JSON mapping of the nbvh.v1 messages with their proto field names (snake_case);
camelCase is accepted on input too. Errors are RFC 9457 problem+json with the stable ``code`` and, for bad
requests, the offending fields in ``invalid_params``.
"""

from __future__ import annotations

import asyncio
import json
from collections.abc import AsyncIterator, Sequence
from typing import Any

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse, Response, StreamingResponse
from google.protobuf import json_format
from google.protobuf.message import Message
from starlette.datastructures import UploadFile
from starlette.requests import ClientDisconnect

from nbvh.proto.nbvh.v1 import service_pb2 as pb
from nbvh.server.auth import Authenticator, Unauthenticated
from nbvh.server.core import ServiceCore, ServiceError, invalid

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


def build_rest_app(core: ServiceCore, auth: Authenticator) -> FastAPI:
    app = FastAPI(
        title="nbvh compression service",
        version="v1",
        description="Submit a 3D asset, follow the training, download the N-BVH bundle. "
        "The same service is served over gRPC (nbvh.v1.CompressionService).",
    )

    @app.exception_handler(ServiceError)
    async def service_error(_request: Request, exc: ServiceError) -> JSONResponse:
        status = HTTP_STATUS.get(exc.status, 500)
        return problem(
            status,
            exc.status.replace("_", " ").capitalize(),
            exc.message,
            exc.reason or exc.status,
            exc.field_violations,
        )

    @app.exception_handler(Unauthenticated)
    async def unauthenticated(_request: Request, exc: Unauthenticated) -> JSONResponse:
        return problem(
            401, "Unauthenticated", str(exc), "UNAUTHENTICATED", headers={"WWW-Authenticate": 'Bearer realm="nbvh"'}
        )

    @app.middleware("http")
    async def count_requests(request: Request, call_next):
        response = await call_next(request)
        route = getattr(request.scope.get("route"), "path", "unmatched")
        core.metrics.requests.labels(
            surface="rest", method=f"{request.method} {route}", code=str(response.status_code)
        ).inc()
        return response

    def tenant(request: Request) -> str:
        return auth.tenant_for(request.headers.get("authorization"))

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
    async def create_job(
        request: Request, filename: str = "", root_file: str = "", spec: str = "", sha256: str = ""
    ) -> JSONResponse:
        who = tenant(request)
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
        header.request_id = request.headers.get("idempotency-key", "")
        job = await core.create_job(who, header, chunks)
        return JSONResponse(to_json(job), status_code=201, headers={"Location": f"/v1/jobs/{job.id}"})

    @app.get("/v1/jobs", summary="List jobs, newest first")
    async def list_jobs(request: Request, page_size: int = 0, page_token: str = "", filter: str = "") -> dict:
        jobs, token = core.list_jobs(tenant(request), page_size, page_token, filter)
        return to_json(pb.ListJobsResponse(jobs=jobs, next_page_token=token))

    @app.get("/v1/jobs/{job_id}", summary="Get a job")
    async def get_job(request: Request, job_id: str) -> dict:
        return to_json(core.get_job(tenant(request), job_id))

    @app.get(
        "/v1/jobs/{job_id}/events",
        summary="Job events as server-sent events",
        description="Replays the job's events (after `after`, or the Last-Event-ID header) and streams new "
        "ones until the job ends. Each event's `id` is its sequence number.",
    )
    async def events(request: Request, job_id: str, after: int = 0) -> StreamingResponse:
        who = tenant(request)
        last = request.headers.get("last-event-id")
        start = int(last) if last and last.isdigit() else after
        core.get_job(who, job_id)  # 404 before the stream starts

        async def stream() -> AsyncIterator[bytes]:
            async for event in core.watch(who, job_id, start):
                name = pb.EventType.Name(event.type).removeprefix("EVENT_").lower()
                data = json.dumps(to_json(event), separators=(",", ":"))
                yield f"id: {event.sequence}\nevent: {name}\ndata: {data}\n\n".encode()

        return StreamingResponse(
            stream(), media_type="text/event-stream", headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"}
        )

    @app.post("/v1/jobs/{job_id}:cancel", summary="Cancel a queued or running job")
    async def cancel(request: Request, job_id: str) -> dict:
        return to_json(await core.cancel(tenant(request), job_id))

    @app.delete("/v1/jobs/{job_id}", summary="Delete a job and its bundle")
    async def delete(request: Request, job_id: str) -> dict:
        await core.delete(tenant(request), job_id)
        return {"id": job_id}

    @app.get("/v1/jobs/{job_id}/bundle", summary="Download the bundle (supports Range)")
    async def bundle(request: Request, job_id: str) -> Response:
        who = tenant(request)
        info = core.bundle_info(who, job_id)
        headers = {
            "Accept-Ranges": "bytes",
            "ETag": f'"{info.sha256}"',
            "X-Nbvh-Sha256": info.sha256,
            "Content-Disposition": f'attachment; filename="{job_id}.nbvh"',
        }
        span = _parse_range(request.headers.get("range"), info.size)
        if span is None:
            headers["Content-Length"] = str(info.size)
            return StreamingResponse(core.read_bundle(who, job_id), media_type="application/x-nbvh", headers=headers)
        start, end = span
        headers["Content-Range"] = f"bytes {start}-{end - 1}/{info.size}"
        headers["Content-Length"] = str(end - start)
        return StreamingResponse(
            core.read_bundle(who, job_id, start, end), status_code=206, media_type="application/x-nbvh", headers=headers
        )

    @app.get(
        "/v1/jobs/{job_id}/bundle:url",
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

    @app.get("/v1/jobs/{job_id}/report", summary="Metrics of a finished job, with links to its images")
    async def report(request: Request, job_id: str) -> dict:
        stored = core.report(tenant(request), job_id, with_images=True)
        return {
            "job_id": job_id,
            "metrics": json.loads(stored.metrics_json),
            "images": [
                {"name": n, "media_type": t, "url": f"/v1/jobs/{job_id}/report/{n}"} for n, t, _ in stored.images
            ],
        }

    @app.get("/v1/jobs/{job_id}/report/{name}", summary="One image of a job's report")
    async def report_image(request: Request, job_id: str, name: str) -> Response:
        found = core.report_image(tenant(request), job_id, name)
        if found is None:
            raise ServiceError("NOT_FOUND", f"job {job_id} has no report image {name!r}", "REPORT_NOT_FOUND")
        return Response(found[1], media_type=found[0])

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
