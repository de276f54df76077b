"""The asyncio client (grpc.aio), for tools that already run an event loop. Same methods as :class:`Client`."""

from __future__ import annotations

import asyncio
import builtins
import os
import time
from collections.abc import AsyncIterator, Callable, Sequence
from pathlib import Path

import grpc

from nbvh.client.api.errors import ApiError, from_rpc_error, submit_retry_delay
from nbvh.client.api.settings import ClientSettings
from nbvh.client.api.sync_client import (
    RATE_LIMIT_MAX_WAIT_S,
    SUBMIT_RETRIES,
    TERMINAL_EVENTS,
    channel_options,
    credentials_for,
)
from nbvh.client.api.upload import UploadProgress, make_spec, new_request_id, prepare_upload, request_stream
from nbvh.client.digest import file_sha256
from nbvh.proto.nbvh.v1 import service_pb2 as pb
from nbvh.proto.nbvh.v1 import service_pb2_grpc as pb_grpc


class AsyncClient:
    def __init__(
        self,
        server: str | None = None,
        token: str | None = None,
        *,
        profile: str | None = None,
        ca_file: str | None = None,
    ):
        self.settings = ClientSettings.resolve(server, token, profile, ca_file)
        creds = credentials_for(self.settings)
        self._channel = (
            grpc.aio.secure_channel(self.settings.target, creds, channel_options())
            if creds
            else grpc.aio.insecure_channel(self.settings.target, channel_options())
        )
        self._stub = pb_grpc.CompressionServiceStub(self._channel)
        self._metadata = (("authorization", f"Bearer {self.settings.token}"),) if self.settings.token else ()

    async def close(self) -> None:
        await self._channel.close()

    async def __aenter__(self) -> AsyncClient:
        return self

    async def __aexit__(self, *_exc) -> None:
        await self.close()

    async def _call(self, method, request):
        try:
            return await method(request, metadata=self._metadata)
        except grpc.RpcError as exc:
            raise from_rpc_error(exc) from None

    async def submit(
        self,
        asset: str | os.PathLike,
        spec: pb.JobSpec | None = None,
        *,
        root_file: str = "",
        on_upload: UploadProgress | None = None,
        request_id: str | None = None,
        retries: int = SUBMIT_RETRIES,
        **spec_fields,
    ) -> pb.Job:
        """As :meth:`Client.submit` (retried on UNAVAILABLE, and after a rate limit's delay, with the same request
        id)."""
        full_spec = make_spec(spec, **spec_fields)
        request_id = request_id or new_request_id()
        with prepare_upload(asset, root_file) as upload:
            for attempt in range(retries + 1):
                try:
                    return await self._stub.CreateJob(
                        request_stream(upload, full_spec, on_upload, request_id=request_id), metadata=self._metadata
                    )
                except grpc.RpcError as exc:
                    error = from_rpc_error(exc)
                    delay = submit_retry_delay(error, attempt, RATE_LIMIT_MAX_WAIT_S)
                    if delay is None or attempt == retries:
                        raise error from None
                await asyncio.sleep(delay)
        raise AssertionError("unreachable")

    async def get(self, job_id: str) -> pb.Job:
        return await self._call(self._stub.GetJob, pb.GetJobRequest(id=job_id))

    async def list(self, filter: str = "", page_size: int = 50) -> AsyncIterator[pb.Job]:
        token = ""
        while True:
            page = await self._call(
                self._stub.ListJobs, pb.ListJobsRequest(page_size=page_size, page_token=token, filter=filter)
            )
            for job in page.jobs:
                yield job
            token = page.next_page_token
            if not token:
                return

    async def watch(
        self, job_id: str, after_sequence: int = 0, timeout_s: float | None = None
    ) -> AsyncIterator[pb.JobEvent]:
        """As :meth:`Client.watch`."""
        last, retries = after_sequence, 0
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            try:
                remaining = None if deadline is None else max(0.001, deadline - time.monotonic())
                async for event in self._stub.WatchJob(
                    pb.WatchJobRequest(id=job_id, after_sequence=last), metadata=self._metadata, timeout=remaining
                ):
                    last, retries = event.sequence, 0
                    yield event
                    if event.type in TERMINAL_EVENTS:
                        return
                return
            except grpc.RpcError as exc:
                if exc.code() not in (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.INTERNAL) or retries >= 30:
                    raise from_rpc_error(exc) from None
                retries += 1
                await asyncio.sleep(min(2.0, 0.2 * retries))

    async def wait(
        self, job_id: str, on_event: Callable[[pb.JobEvent], None] | None = None, timeout_s: float | None = None
    ) -> pb.Job:
        """As :meth:`Client.wait`."""
        async for event in self.watch(job_id, timeout_s=timeout_s):
            if on_event:
                on_event(event)
        return await self.get(job_id)

    async def cancel(self, job_id: str) -> pb.Job:
        return await self._call(self._stub.CancelJob, pb.CancelJobRequest(id=job_id))

    async def delete(self, job_id: str) -> None:
        await self._call(self._stub.DeleteJob, pb.DeleteJobRequest(id=job_id))

    async def report(self, job_id: str) -> pb.Report:
        return await self._call(self._stub.GetReport, pb.GetReportRequest(id=job_id))

    async def add_webhook(
        self, url: str, events: Sequence[str] = (), description: str = ""
    ) -> pb.CreateWebhookResponse:
        """As :meth:`Client.add_webhook`."""
        request = pb.CreateWebhookRequest(url=url, events=list(events), description=description)
        return await self._call(self._stub.CreateWebhook, request)

    async def webhooks(self) -> builtins.list[pb.Webhook]:
        return list((await self._call(self._stub.ListWebhooks, pb.ListWebhooksRequest())).webhooks)

    async def remove_webhook(self, webhook_id: str) -> None:
        await self._call(self._stub.DeleteWebhook, pb.DeleteWebhookRequest(id=webhook_id))

    async def webhook_deliveries(self, webhook_id: str = "", page_size: int = 50) -> builtins.list[pb.WebhookDelivery]:
        request = pb.ListWebhookDeliveriesRequest(webhook_id=webhook_id, page_size=page_size)
        return list((await self._call(self._stub.ListWebhookDeliveries, request)).deliveries)

    async def download(self, job_id: str, out: str | os.PathLike, resume: bool = True) -> Path:
        """As :meth:`Client.download`: via ``out.part`` (resumed), offsets checked, the sha256 checked."""
        out = Path(out)
        part = out.with_name(out.name + ".part")
        if not resume:
            part.unlink(missing_ok=True)
        offset = part.stat().st_size if part.exists() else 0
        expected = ""
        try:
            with open(part, "ab") as f:
                async for chunk in self._stub.DownloadBundle(
                    pb.DownloadBundleRequest(id=job_id, offset=offset), metadata=self._metadata
                ):
                    if chunk.offset != offset:
                        raise ApiError("DATA_LOSS", f"chunk at offset {chunk.offset}, expected {offset}")
                    f.write(chunk.data)
                    offset += len(chunk.data)
                    expected = chunk.sha256
        except grpc.RpcError as exc:
            error = from_rpc_error(exc)
            if error.status == "OUT_OF_RANGE" and resume:  # a stale .part longer than this bundle: start over
                part.unlink(missing_ok=True)
                return await self.download(job_id, out, resume=False)
            raise error from None
        expected = expected or (await self.get(job_id)).bundle.sha256
        if file_sha256(part) != expected:
            part.unlink(missing_ok=True)
            raise ApiError(
                "DATA_LOSS", "downloaded bundle does not match its sha256; the partial file was removed, download again"
            )
        os.replace(part, out)
        return out
