"""The blocking client, for DCC tool scripts and the CLI."""

from __future__ import annotations

import builtins
import os
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import grpc

from nbvh.client.api.errors import ApiError, from_rpc_error, submit_retry_delay
from nbvh.client.api.settings import ClientSettings
from nbvh.client.api.upload import UploadProgress, make_spec, new_request_id, prepare_upload, request_stream
from nbvh.client.digest import file_sha256
from nbvh.proto.nbvh.v1 import service_pb2 as pb
from nbvh.proto.nbvh.v1 import service_pb2_grpc as pb_grpc

TERMINAL_EVENTS = frozenset({pb.EVENT_DONE, pb.EVENT_FAILED, pb.EVENT_CANCELLED})
SUBMIT_RETRIES = 3
"""How many times a submit is sent again after a connection failure or a rate limit (with the same request id)."""
RATE_LIMIT_MAX_WAIT_S = 60.0
"""A submission refused by a rate limit is sent again after the server's retry delay when that is at most this."""
DownloadProgress = Callable[[int, int], None]
MAX_MESSAGE = 8 << 20


def channel_options() -> list[tuple[str, int]]:
    return [("grpc.max_receive_message_length", MAX_MESSAGE), ("grpc.max_send_message_length", MAX_MESSAGE)]


def credentials_for(settings: ClientSettings) -> grpc.ChannelCredentials | None:
    if not settings.tls:
        return None
    roots = Path(settings.ca_file).read_bytes() if settings.ca_file else None
    return grpc.ssl_channel_credentials(root_certificates=roots)


class Client:
    """All calls raise :class:`ApiError` (with the server's reason code and offending fields) on failure.
    Arguments left out come from ``NBVH_SERVER`` / ``NBVH_TOKEN`` and the config file (ClientSettings)."""

    def __init__(
        self,
        server: str | None = None,
        token: str | None = None,
        *,
        profile: str | None = None,
        ca_file: str | None = None,
        timeout_s: float | None = None,
    ):
        self.settings = ClientSettings.resolve(server, token, profile, ca_file)
        creds = credentials_for(self.settings)
        self._channel = (
            grpc.secure_channel(self.settings.target, creds, channel_options())
            if creds
            else grpc.insecure_channel(self.settings.target, channel_options())
        )
        self._stub = pb_grpc.CompressionServiceStub(self._channel)
        self._metadata = (("authorization", f"Bearer {self.settings.token}"),) if self.settings.token else ()
        self.timeout_s = timeout_s

    def close(self) -> None:
        self._channel.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *_exc) -> None:
        self.close()

    def _call(self, method, request, timeout: float | None = None):
        try:
            return method(request, metadata=self._metadata, timeout=timeout or self.timeout_s)
        except grpc.RpcError as exc:
            raise from_rpc_error(exc) from None

    # -- jobs ------------------------------------------------------------------------------------------------------
    def submit(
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
        """Upload ``asset`` (a file, or a folder with ``root_file`` naming the asset in it) and create a job.
        ``spec_fields``: the JobSpec knobs by field name, ``name`` and ``labels`` (see :func:`make_spec`).

        The submission carries ``request_id`` (a new UUID when not given). When the connection fails (UNAVAILABLE)
        the upload is sent again, up to ``retries`` times, with the same id, so a lost answer never makes a second
        job: the server answers the job the first attempt created. A refusal by the server's rate limit
        (RESOURCE_EXHAUSTED with a retry delay) is sent again after that delay, within the same ``retries``, when
        the delay is at most ``RATE_LIMIT_MAX_WAIT_S``."""
        full_spec = make_spec(spec, **spec_fields)
        request_id = request_id or new_request_id()
        with prepare_upload(asset, root_file) as upload:
            for attempt in range(retries + 1):
                try:
                    return self._call(
                        self._stub.CreateJob, request_stream(upload, full_spec, on_upload, request_id=request_id)
                    )
                except ApiError as exc:
                    delay = submit_retry_delay(exc, attempt, RATE_LIMIT_MAX_WAIT_S)
                    if delay is None or attempt == retries:
                        raise
                    time.sleep(delay)
        raise AssertionError("unreachable")

    def get(self, job_id: str) -> pb.Job:
        return self._call(self._stub.GetJob, pb.GetJobRequest(id=job_id))

    def list(self, filter: str = "", page_size: int = 50, limit: int | None = None) -> Iterator[pb.Job]:
        """Every job matching ``filter`` ("state=RUNNING label.shot=sq010"), newest first, page by page."""
        token, seen = "", 0
        while True:
            page = self._call(
                self._stub.ListJobs, pb.ListJobsRequest(page_size=page_size, page_token=token, filter=filter)
            )
            for job in page.jobs:
                yield job
                seen += 1
                if limit is not None and seen >= limit:
                    return
            token = page.next_page_token
            if not token:
                return

    def watch(self, job_id: str, after_sequence: int = 0, timeout_s: float | None = None) -> Iterator[pb.JobEvent]:
        """Events of the job (after ``after_sequence``) until it ends. Reconnects when the stream breaks, resuming
        after the last event received, so a server restart or a dropped connection loses no event. With
        ``timeout_s``, gives up after that many seconds in all with ``ApiError`` status DEADLINE_EXCEEDED."""
        last = after_sequence
        retries = 0
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            try:
                remaining = None if deadline is None else max(0.001, deadline - time.monotonic())
                stream = self._stub.WatchJob(
                    pb.WatchJobRequest(id=job_id, after_sequence=last), metadata=self._metadata, timeout=remaining
                )
                for event in stream:
                    last, retries = event.sequence, 0
                    yield event
                    if event.type in TERMINAL_EVENTS:
                        return
                return
            except grpc.RpcError as exc:
                if exc.code() not in (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.INTERNAL) or retries >= 30:
                    raise from_rpc_error(exc) from None
                retries += 1
                time.sleep(min(2.0, 0.2 * retries))

    def wait(
        self, job_id: str, on_event: Callable[[pb.JobEvent], None] | None = None, timeout_s: float | None = None
    ) -> pb.Job:
        """Block until the job ends (or ``timeout_s`` passes: ``ApiError`` DEADLINE_EXCEEDED); returns the final
        job."""
        for event in self.watch(job_id, timeout_s=timeout_s):
            if on_event:
                on_event(event)
        return self.get(job_id)

    def cancel(self, job_id: str) -> pb.Job:
        return self._call(self._stub.CancelJob, pb.CancelJobRequest(id=job_id))

    def delete(self, job_id: str) -> None:
        self._call(self._stub.DeleteJob, pb.DeleteJobRequest(id=job_id))

    def report(self, job_id: str) -> pb.Report:
        return self._call(self._stub.GetReport, pb.GetReportRequest(id=job_id))

    # -- webhooks ----------------------------------------------------------------------------------------------
    def add_webhook(self, url: str, events: Sequence[str] = (), description: str = "") -> pb.CreateWebhookResponse:
        """Subscribe ``url`` to this tenant's job events (default: succeeded, failed, cancelled); the response's
        ``secret`` (shown once) verifies each POST's ``webhook-signature`` (Standard Webhooks)."""
        request = pb.CreateWebhookRequest(url=url, events=list(events), description=description)
        return self._call(self._stub.CreateWebhook, request)

    def webhooks(self) -> builtins.list[pb.Webhook]:
        return list(self._call(self._stub.ListWebhooks, pb.ListWebhooksRequest()).webhooks)

    def remove_webhook(self, webhook_id: str) -> None:
        self._call(self._stub.DeleteWebhook, pb.DeleteWebhookRequest(id=webhook_id))

    def webhook_deliveries(self, webhook_id: str = "", page_size: int = 50) -> builtins.list[pb.WebhookDelivery]:
        """The delivery log, newest first (one webhook's with ``webhook_id``)."""
        request = pb.ListWebhookDeliveriesRequest(webhook_id=webhook_id, page_size=page_size)
        return list(self._call(self._stub.ListWebhookDeliveries, request).deliveries)

    def download(
        self, job_id: str, out: str | os.PathLike, on_progress: DownloadProgress | None = None, resume: bool = True
    ) -> Path:
        """Write the bundle to ``out``. Bytes go to ``out.part`` first; an interrupted download resumes from it,
        and the whole file's sha256 is checked before ``out`` appears."""
        out = Path(out)
        part = out.with_name(out.name + ".part")
        offset = part.stat().st_size if resume and part.exists() else 0
        if not resume:
            part.unlink(missing_ok=True)
        expected = ""
        total = 0
        try:
            with open(part, "ab") as f:
                for chunk in self._stub.DownloadBundle(
                    pb.DownloadBundleRequest(id=job_id, offset=offset), metadata=self._metadata
                ):
                    if chunk.offset != offset:
                        raise ApiError("DATA_LOSS", f"chunk at offset {chunk.offset}, expected {offset}")
                    f.write(chunk.data)
                    offset += len(chunk.data)
                    expected, total = chunk.sha256, chunk.total_size
                    if on_progress:
                        on_progress(offset, total)
        except grpc.RpcError as exc:
            error = from_rpc_error(exc)
            if error.status == "OUT_OF_RANGE":  # a stale .part longer than this bundle: start over
                part.unlink(missing_ok=True)
                if resume:
                    return self.download(job_id, out, on_progress, resume=False)
            raise error from None
        if not expected:  # the .part already held the whole file: ask for its checksum
            info = self.get(job_id).bundle
            expected, total = info.sha256, info.size
        digest = file_sha256(part)
        if digest != expected:
            part.unlink(missing_ok=True)
            raise ApiError(
                "DATA_LOSS",
                f"downloaded bundle sha256 {digest} != {expected}; the partial file was removed, download again",
            )
        os.replace(part, out)
        return out
