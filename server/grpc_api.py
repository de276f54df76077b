"""The gRPC face of the service (grpc.aio): CompressionService, health checking and reflection.

Errors carry google.rpc.Status details: ErrorInfo (the stable reason code) and, for INVALID_ARGUMENT,
BadRequest field violations, so a client can tell exactly which part of its request is wrong; a rate limit's
refusal carries RetryInfo (when to try again).
"""

from __future__ import annotations

import contextvars
import functools
import logging
from collections.abc import AsyncIterator

import grpc
from google.protobuf import any_pb2
from google.rpc import code_pb2, error_details_pb2, status_pb2
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection
from grpc_status import rpc_status

from nbvh.proto.nbvh.v1 import service_pb2 as pb
from nbvh.proto.nbvh.v1 import service_pb2_grpc as pb_grpc
from nbvh.server.auth import Authenticator, Unauthenticated
from nbvh.server.core import ServiceCore, ServiceError
from nbvh.server.rate_limit import RateLimiter
from nbvh.server.webhook_api import WebhookApi

SERVICE_NAME = pb.DESCRIPTOR.services_by_name["CompressionService"].full_name
ERROR_DOMAIN = "nbvh.dev"
log = logging.getLogger("nbvh.server.grpc")
_TENANT: contextvars.ContextVar[str | None] = contextvars.ContextVar("nbvh_tenant", default=None)
"""The caller's tenant once the rate limit authenticated it, for the rest of the same RPC."""


def error_status(exc: ServiceError) -> grpc.Status:
    info = any_pb2.Any()
    info.Pack(error_details_pb2.ErrorInfo(reason=exc.reason or exc.status, domain=ERROR_DOMAIN))
    details = [info]
    if exc.field_violations:
        bad = any_pb2.Any()
        bad.Pack(
            error_details_pb2.BadRequest(
                field_violations=[
                    error_details_pb2.BadRequest.FieldViolation(field=f, description=d) for f, d in exc.field_violations
                ]
            )
        )
        details.append(bad)
    if exc.retry_after_s > 0:
        retry = error_details_pb2.RetryInfo()
        retry.retry_delay.FromMilliseconds(max(1, round(exc.retry_after_s * 1000)))
        packed = any_pb2.Any()
        packed.Pack(retry)
        details.append(packed)
    return rpc_status.to_status(
        status_pb2.Status(code=code_pb2.Code.Value(exc.status), message=exc.message, details=details)
    )


def _handles_errors(method):
    """Turn ServiceError / Unauthenticated / bugs into the matching gRPC status, for unary and server-streaming
    methods alike."""

    async def fail(self, name: str, exc: Exception, context) -> None:
        if isinstance(exc, ServiceError):
            self._count(name, exc.status)
            await context.abort_with_status(error_status(exc))
        elif isinstance(exc, Unauthenticated):
            self._count(name, "UNAUTHENTICATED")
            await context.abort(grpc.StatusCode.UNAUTHENTICATED, str(exc))
        else:  # a bug, not the caller's fault: log it here, tell the caller no internals
            log.error("gRPC %s failed", name, exc_info=exc)
            self._count(name, "INTERNAL")
            await context.abort(grpc.StatusCode.INTERNAL, f"internal error in {name}; the server log has the details")

    if getattr(method, "_streams", False):

        @functools.wraps(method)
        async def streaming(self, request, context):
            _TENANT.set(None)  # (each RPC runs in a task of its own, on a copy of the server's context)
            try:
                await self._admit(method.__name__, context)
                async for item in method(self, request, context):
                    yield item
            except grpc.aio.AbortError:
                raise
            except Exception as exc:
                await fail(self, method.__name__, exc, context)
            else:
                self._count(method.__name__, "OK")

        return streaming

    @functools.wraps(method)
    async def unary(self, request, context):
        _TENANT.set(None)
        try:
            await self._admit(method.__name__, context)
            result = await method(self, request, context)
        except grpc.aio.AbortError:
            raise
        except Exception as exc:
            await fail(self, method.__name__, exc, context)
        self._count(method.__name__, "OK")
        return result

    return unary


def _streams(method):
    method._streams = True
    return method


class CompressionServicer(pb_grpc.CompressionServiceServicer):
    def __init__(
        self,
        core: ServiceCore,
        auth: Authenticator,
        limiter: RateLimiter | None = None,
        webhooks: WebhookApi | None = None,
    ):
        self.core = core
        self.auth = auth
        self.limiter = limiter
        self.webhooks = webhooks

    def _tenant(self, context: grpc.aio.ServicerContext) -> str:
        known = _TENANT.get()
        if known is not None:
            return known
        metadata = dict(context.invocation_metadata() or ())
        return self.auth.tenant_for(metadata.get("authorization"))

    async def _admit(self, method: str, context: grpc.aio.ServicerContext) -> None:
        """The caller's rate limits (``rate_limit.py``), before the RPC reads anything of its request stream."""
        if self.limiter is None or not self.limiter.enabled:
            return
        metadata = dict(context.invocation_metadata() or ())
        tenant, token = self.auth.caller(metadata.get("authorization"))
        _TENANT.set(tenant)
        await self.limiter.admit(tenant, "grpc", submission=method == "CreateJob", token=token)

    def _count(self, method: str, code: str) -> None:
        self.core.metrics.requests.labels(surface="grpc", method=method, code=code).inc()

    @_handles_errors
    async def CreateJob(self, request_iterator: AsyncIterator[pb.CreateJobRequest], context) -> pb.Job:
        tenant = self._tenant(context)
        stream = request_iterator.__aiter__()
        try:
            first = await stream.__anext__()
        except StopAsyncIteration:
            raise ServiceError(
                "INVALID_ARGUMENT",
                "empty request stream: send an UploadHeader first",
                "MISSING_HEADER",
                [("header", "missing")],
            ) from None
        if first.WhichOneof("payload") != "header":
            raise ServiceError(
                "INVALID_ARGUMENT",
                "the first CreateJobRequest must carry the UploadHeader",
                "MISSING_HEADER",
                [("header", "missing")],
            )

        async def chunks() -> AsyncIterator[bytes]:
            async for message in stream:
                if message.WhichOneof("payload") != "chunk":
                    raise ServiceError(
                        "INVALID_ARGUMENT",
                        "only the first CreateJobRequest may carry a header",
                        "DUPLICATE_HEADER",
                        [("header", "sent twice")],
                    )
                yield message.chunk

        return await self.core.create_job(tenant, first.header, chunks())

    @_handles_errors
    async def GetJob(self, request: pb.GetJobRequest, context) -> pb.Job:
        return self.core.get_job(self._tenant(context), request.id)

    @_handles_errors
    async def ListJobs(self, request: pb.ListJobsRequest, context) -> pb.ListJobsResponse:
        jobs, token = self.core.list_jobs(self._tenant(context), request.page_size, request.page_token, request.filter)
        return pb.ListJobsResponse(jobs=jobs, next_page_token=token)

    @_handles_errors
    @_streams
    async def WatchJob(self, request: pb.WatchJobRequest, context) -> AsyncIterator[pb.JobEvent]:
        async for event in self.core.watch(self._tenant(context), request.id, request.after_sequence):
            yield event

    @_handles_errors
    async def CancelJob(self, request: pb.CancelJobRequest, context) -> pb.Job:
        return await self.core.cancel(self._tenant(context), request.id)

    @_handles_errors
    async def DeleteJob(self, request: pb.DeleteJobRequest, context) -> pb.DeleteJobResponse:
        await self.core.delete(self._tenant(context), request.id)
        return pb.DeleteJobResponse(id=request.id)

    @_handles_errors
    @_streams
    async def DownloadBundle(self, request: pb.DownloadBundleRequest, context) -> AsyncIterator[pb.BundleChunk]:
        tenant = self._tenant(context)
        info = self.core.bundle_info(tenant, request.id)
        offset = request.offset
        async for data in self.core.read_bundle(tenant, request.id, offset):
            yield pb.BundleChunk(offset=offset, data=data, total_size=info.size, sha256=info.sha256)
            offset += len(data)

    @_handles_errors
    async def GetReport(self, request: pb.GetReportRequest, context) -> pb.Report:
        report = self.core.report(self._tenant(context), request.id)
        return pb.Report(
            job_id=request.id,
            metrics_json=report.metrics_json,
            images=[pb.ReportImage(name=n, media_type=t, data=d) for n, t, d in report.images],
        )

    def _webhook_api(self) -> WebhookApi:
        if self.webhooks is None:  # a servicer built without the app's (tests): subscriptions work, nothing sends
            from nbvh.server.store.webhooks import WebhookStore

            self.webhooks = WebhookApi(WebhookStore(self.core.store), self.core.config)
        return self.webhooks

    @_handles_errors
    async def CreateWebhook(self, request: pb.CreateWebhookRequest, context) -> pb.CreateWebhookResponse:
        return await self._webhook_api().create(self._tenant(context), request)

    @_handles_errors
    async def ListWebhooks(self, request: pb.ListWebhooksRequest, context) -> pb.ListWebhooksResponse:
        return await self._webhook_api().list(self._tenant(context))

    @_handles_errors
    async def DeleteWebhook(self, request: pb.DeleteWebhookRequest, context) -> pb.DeleteWebhookResponse:
        return await self._webhook_api().delete(self._tenant(context), request.id)

    @_handles_errors
    async def ListWebhookDeliveries(
        self, request: pb.ListWebhookDeliveriesRequest, context
    ) -> pb.ListWebhookDeliveriesResponse:
        return await self._webhook_api().deliveries(self._tenant(context), request)


async def build_grpc_server(
    core: ServiceCore,
    auth: Authenticator,
    host: str,
    port: int,
    credentials: grpc.ServerCredentials | None = None,
    max_message_bytes: int = 8 << 20,
    limiter: RateLimiter | None = None,
    webhooks: WebhookApi | None = None,
) -> tuple[grpc.aio.Server, int, health.aio.HealthServicer]:
    """The server with every service registered (not started yet), the port it bound and its health servicer."""
    server = grpc.aio.server(
        options=[
            ("grpc.max_receive_message_length", max_message_bytes),
            ("grpc.max_send_message_length", max_message_bytes),
        ]
    )
    pb_grpc.add_CompressionServiceServicer_to_server(CompressionServicer(core, auth, limiter, webhooks), server)
    health_servicer = health.aio.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    reflection.enable_server_reflection([SERVICE_NAME, health.SERVICE_NAME, reflection.SERVICE_NAME], server)
    address = f"{host}:{port}" if ":" not in host else f"[{host}]:{port}"
    bound = server.add_secure_port(address, credentials) if credentials else server.add_insecure_port(address)
    if bound == 0:
        raise OSError(f"cannot bind gRPC to {address}")
    for name in ("", SERVICE_NAME):
        await health_servicer.set(name, health_pb2.HealthCheckResponse.SERVING)
    return server, bound, health_servicer
