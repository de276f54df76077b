"""The service itself, independent of the wire: gRPC (``grpc_api``) and REST (``rest_api``) are thin faces over
one :class:`ServiceCore`, so both behave identically and are tested against the same rules."""

from __future__ import annotations

import asyncio
import hashlib
import logging
import os
import re
import tempfile
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from pathlib import Path

from nbvh.proto import job_spec, scene_mode
from nbvh.proto.job_spec import SpecError, spec_key
from nbvh.proto.nbvh.v1 import service_pb2 as pb
from nbvh.server import transitions
from nbvh.server.config import ServerConfig
from nbvh.server.dispatch import DispatchContext, Dispatcher, make_dispatcher
from nbvh.server.events import EventHub, record_change
from nbvh.server.followers import RESOLVE_INTERVAL_S, resolve_followers
from nbvh.server.metrics import ServiceMetrics
from nbvh.server.reports import StoredReport, load_report, report_image
from nbvh.server.store.blobs import BlobStore, LocalBlobStore
from nbvh.server.store.jobs import ACTIVE_STATES, DuplicateRequest, JobStore, NotFound, new_job_id, now_timestamp
from nbvh.worker.intake import AssetError, PackageLimits, inspect_upload

TERMINAL_EVENTS = frozenset({pb.EVENT_DONE, pb.EVENT_FAILED, pb.EVENT_CANCELLED})
WATCH_POLL_S = 2.0
DOWNLOAD_CHUNK = 1 << 20
log = logging.getLogger("nbvh.server.core")
MAX_PAGE_SIZE = 500
SEQUENCE_MAX = 2**63 - 1
"""The largest event sequence the store can hold (a signed 64-bit column)."""
REQUEST_ID = re.compile(r"[A-Za-z0-9._:-]{1,128}")


@dataclass
class ServiceError(Exception):
    """An error the caller can act on. ``status`` is a gRPC status name; REST maps it to an HTTP status."""

    status: str
    message: str
    reason: str = ""
    """Stable machine-readable code (e.g. "ASSET_UNSAFE_ARCHIVE", "UPLOAD_TOO_LARGE")."""
    field_violations: list[tuple[str, str]] = field(default_factory=list)
    """(field, what is wrong) for INVALID_ARGUMENT."""
    retry_after_s: float = 0.0
    """For a rate limit: when to try again (REST ``Retry-After``, gRPC ``google.rpc.RetryInfo``); 0: not said."""

    def __str__(self) -> str:
        return self.message


def invalid(message: str, reason: str, field_name: str = "") -> ServiceError:
    return ServiceError("INVALID_ARGUMENT", message, reason, [(field_name, message)] if field_name else [])


class ServiceCore:
    def __init__(self, config: ServerConfig):
        self.config = config
        data = Path(config.data_dir)
        data.mkdir(parents=True, exist_ok=True)
        self.store = JobStore(config.database)
        if config.blob_url:
            from nbvh.server.store.s3_blobs import S3BlobStore

            self.blobs: BlobStore = S3BlobStore(
                config.blob_url, config.s3_endpoint_url, config.s3_region, config.s3_public_endpoint_url
            )
        else:
            self.blobs = LocalBlobStore(data / "blobs")
        self.incoming = data / "incoming"
        self.incoming.mkdir(exist_ok=True)
        for stale in self.incoming.iterdir():  # uploads cut off by a crash; never acknowledged
            stale.unlink(missing_ok=True)
        self.metrics = ServiceMetrics()
        self.limits = PackageLimits(
            max_upload_bytes=config.max_upload_bytes,
            max_unpacked_bytes=config.max_unpacked_bytes,
            max_files=config.max_archive_files,
        )
        if config.broker_url:
            from nbvh.server.events import RedisEventHub

            self.hub: EventHub = RedisEventHub(config.broker_url)
        else:
            self.hub = EventHub()
        self.dispatcher: Dispatcher = make_dispatcher(
            DispatchContext(self.store, self.blobs, self.hub, self.metrics, config, self.limits)
        )
        # Digests of uploads between "stored" and "job recorded": no delete or sweep may remove them meanwhile.
        self._pending_digests: dict[str, int] = {}
        self._cleanup_task: asyncio.Task | None = None
        self._follow_task: asyncio.Task | None = None

    async def start(self) -> None:
        await self.hub.start()
        await self.dispatcher.start()
        if self.config.retention_s > 0:
            self._cleanup_task = asyncio.create_task(self._cleanup_loop())
        self._follow_task = asyncio.create_task(self._follow_loop())

    async def stop(self) -> None:
        for task in (self._cleanup_task, self._follow_task):
            if task:
                task.cancel()
        await self.dispatcher.stop()
        await self.hub.stop()
        self.store.close()

    def ready(self) -> bool:
        try:
            self.store.count_active("")
            return self.blobs.ready() and self.dispatcher.ready()
        except Exception:
            return False

    # -- create ------------------------------------------------------------------------------------------------------
    async def create_job(self, tenant: str, header: pb.UploadHeader, chunks: AsyncIterator[bytes]) -> pb.Job:
        try:
            return await self._create_job(tenant, header, chunks)
        except ServiceError as exc:
            self.metrics.rejected.labels(code=exc.reason or exc.status).inc()
            raise

    async def _create_job(self, tenant: str, header: pb.UploadHeader, chunks: AsyncIterator[bytes]) -> pb.Job:
        self._check_header(header)
        # Store calls leave the event loop: on PostgreSQL each is a network round trip.
        earlier = None
        if header.request_id:
            earlier = await asyncio.to_thread(self.store.find_by_request, tenant, header.request_id)
        if earlier is not None:
            # A retry of a submission that was recorded: read the upload to be sure it is the same one, but do
            # not count it against the tenant's limit (it adds no job).
            spool, digest, _ = await self._receive(header, chunks)
            spool.unlink(missing_ok=True)
            return await asyncio.to_thread(self._repeated_request, earlier, header, digest)
        if await asyncio.to_thread(self.store.count_active, tenant) >= self.config.max_active_jobs_per_tenant:
            raise ServiceError(
                "RESOURCE_EXHAUSTED",
                f"tenant {tenant!r} already has "
                f"{self.config.max_active_jobs_per_tenant} queued or running jobs; wait for some to "
                "finish or cancel them",
                "TOO_MANY_ACTIVE_JOBS",
            )
        spool, digest, size = await self._receive(header, chunks)
        try:
            try:
                await asyncio.to_thread(inspect_upload, spool, header.filename, header.root_file, self.limits)
            except AssetError as exc:
                raise invalid(exc.message, f"ASSET_{exc.code.upper()}", "asset") from None
            self._pending_digests[digest] = self._pending_digests.get(digest, 0) + 1
            try:
                # Durable before the job exists: local disk renames the fsynced spool file into place, S3 answers
                # the PUT only once the object is stored.
                await asyncio.to_thread(self.blobs.put_file, spool, digest, True)
                try:
                    job = await asyncio.to_thread(self._register, tenant, header, digest, size)
                except DuplicateRequest:  # the same request_id, sent twice at once: the other one got there first
                    earlier = await asyncio.to_thread(self.store.find_by_request, tenant, header.request_id)
                    if earlier is None:  # and was deleted in between
                        raise ServiceError(
                            "UNAVAILABLE",
                            "a concurrent submission with this request_id was just deleted; send it again",
                            "REQUEST_ID_RACE",
                        ) from None
                    return await asyncio.to_thread(self._repeated_request, earlier, header, digest)
                if job.state == pb.QUEUED and not job.follows:
                    self.dispatcher.submit(job.id)
                return job
            finally:
                self._pending_digests[digest] -= 1
                if not self._pending_digests[digest]:
                    del self._pending_digests[digest]
        finally:
            spool.unlink(missing_ok=True)

    def _repeated_request(self, earlier: pb.Job, header: pb.UploadHeader, digest: str) -> pb.Job:
        """The job an earlier submission with this request_id created, if this one asks for the same thing."""
        spec = self._effective_spec(header)
        differences = [
            what
            for what, same in (
                ("asset bytes", earlier.asset_sha256 == digest),
                ("file name", earlier.asset_filename == header.filename),
                ("root file", self.store.get_row(earlier.id).root_file == header.root_file),
                ("spec", earlier.spec == spec),
            )
            if not same
        ]
        if differences:
            raise ServiceError(
                "ALREADY_EXISTS",
                f"request_id {header.request_id!r} was already used by job "
                f"{earlier.id} for a different submission ({', '.join(differences)} differ); use a "
                "new request_id for a new submission",
                "REQUEST_ID_REUSED",
                [("header.request_id", "already used for a different submission")],
            )
        return earlier

    @staticmethod
    def _effective_spec(header: pb.UploadHeader) -> pb.JobSpec:
        spec = pb.JobSpec()
        spec.CopyFrom(header.spec)
        if not spec.display_name:
            spec.display_name = header.filename
        return spec

    def _check_header(self, header: pb.UploadHeader) -> None:
        if not header.filename or "/" in header.filename or "\\" in header.filename or header.filename in (".", ".."):
            raise invalid(
                "header.filename must be a plain file name such as 'chair.glb'", "BAD_FILENAME", "header.filename"
            )
        if header.size > self.config.max_upload_bytes:
            raise invalid(
                f"upload of {header.size} bytes exceeds this server's limit of {self.config.max_upload_bytes} bytes",
                "UPLOAD_TOO_LARGE",
                "header.size",
            )
        if header.sha256 and (len(header.sha256) != 64 or any(c not in "0123456789abcdef" for c in header.sha256)):
            raise invalid("header.sha256 must be 64 lowercase hex digits", "BAD_CHECKSUM", "header.sha256")
        if header.request_id and not REQUEST_ID.fullmatch(header.request_id):
            raise invalid(
                "header.request_id must be 1 to 128 of A-Z a-z 0-9 . _ : - (a UUID, say)",
                "BAD_REQUEST_ID",
                "header.request_id",
            )
        if header.spec.device == pb.DEVICE_GPU and not self.dispatcher.has_gpu:
            raise ServiceError(
                "FAILED_PRECONDITION",
                "spec.device is GPU but this server has no GPU worker",
                "NO_GPU_WORKER",
                [("spec.device", "no GPU worker")],
            )
        try:
            job_spec.validate(header.spec)
        except SpecError as exc:
            raise invalid(str(exc), "INVALID_SPEC", f"spec.{exc.field}") from None

    async def _receive(self, header: pb.UploadHeader, chunks: AsyncIterator[bytes]) -> tuple[Path, str, int]:
        """Stream the upload into a private spool file (hashing as it arrives), checked and fsynced."""
        limit = self.config.max_upload_bytes
        fd, name = tempfile.mkstemp(prefix="upload-", dir=self.incoming)
        spool = Path(name)
        digest = hashlib.sha256()
        size = 0
        try:
            with os.fdopen(fd, "wb") as f:
                async for chunk in chunks:
                    size += len(chunk)
                    if size > limit:
                        raise invalid(
                            f"upload exceeds this server's limit of {limit} bytes", "UPLOAD_TOO_LARGE", "asset"
                        )
                    if header.size and size > header.size:
                        raise invalid(
                            f"upload is larger than the {header.size} bytes its header announced",
                            "SIZE_MISMATCH",
                            "header.size",
                        )
                    f.write(chunk)
                    digest.update(chunk)
                if size == 0:
                    raise invalid(f"{header.filename}: the upload is empty (0 bytes)", "ASSET_EMPTY", "asset")
                if header.size and size != header.size:
                    raise invalid(
                        f"upload ended after {size} of the {header.size} bytes its header announced (interrupted?)",
                        "SIZE_MISMATCH",
                        "header.size",
                    )
                if header.sha256 and digest.hexdigest() != header.sha256:
                    raise invalid(
                        f"upload sha256 is {digest.hexdigest()}, not the {header.sha256} its header announced",
                        "CHECKSUM_MISMATCH",
                        "header.sha256",
                    )
                f.flush()
                await asyncio.to_thread(os.fsync, f.fileno())
        except BaseException:
            spool.unlink(missing_ok=True)
            raise
        self.metrics.upload_bytes.inc(size)
        return spool, digest.hexdigest(), size

    def _register(self, tenant: str, header: pb.UploadHeader, digest: str, size: int) -> pb.Job:
        spec = self._effective_spec(header)
        job = pb.Job(
            id=new_job_id(),
            spec=spec,
            tenant=tenant,
            asset_filename=header.filename,
            asset_sha256=digest,
            asset_size=size,
            request_id=header.request_id,
        )
        job.name = f"jobs/{job.id}"
        job.create_time.CopyFrom(now_timestamp())
        cache_key = f"{digest}:{header.root_file}:{spec_key(spec)}"
        # A dry run is cheap and its report names its own job: never cached, never following another.
        earlier = None if spec.dry_run else self.store.find_succeeded(tenant, cache_key)
        if earlier is not None and self.blobs.exists(earlier.bundle.sha256):
            event = transitions.succeeded(job, earlier.bundle, cached=True, report_files=earlier.report_files)
            job.progress.CopyFrom(earlier.progress)
            self.store.create(job, header.root_file, cache_key, first_event=event)
            self.metrics.observe_event(event)
            self.metrics.submitted.labels(cached="true").inc()
            return job
        leader = None if spec.dry_run else self.store.find_in_flight(tenant, cache_key)
        if leader is not None:
            job.follows = leader.id  # trains only if that job ends without a bundle (see followers.py)
        event = transitions.queued(job)
        self.store.create(job, header.root_file, cache_key, first_event=event)
        self.metrics.submitted.labels(cached="following" if leader is not None else "false").inc()
        return job

    # -- read --------------------------------------------------------------------------------------------------------
    def get_job(self, tenant: str, job_id: str) -> pb.Job:
        try:
            job = self.store.get(job_id)
        except NotFound:
            job = None
        if job is None or job.tenant != tenant:  # another tenant's job does not exist, as far as this caller knows
            raise ServiceError("NOT_FOUND", f"no job {job_id!r}", "JOB_NOT_FOUND")
        return job

    def list_jobs(
        self, tenant: str, page_size: int = 0, page_token: str = "", filter_text: str = ""
    ) -> tuple[list[pb.Job], str]:
        states, labels = parse_filter(filter_text)
        size = min(page_size or 50, MAX_PAGE_SIZE)
        try:
            return self.store.list(tenant, size, page_token, states, labels)
        except ValueError as exc:
            raise invalid(str(exc), "BAD_PAGE_TOKEN", "page_token") from None

    async def watch(self, tenant: str, job_id: str, after: int = 0) -> AsyncIterator[pb.JobEvent]:
        """Every event after ``after``, live, until the job ends (or immediately, for an ended job)."""
        await asyncio.to_thread(self.get_job, tenant, job_id)
        # gRPC's after_sequence is a uint64 and the store's sequences are signed 64-bit: nothing lies past 2^63 - 1,
        # and a larger value would overflow the query (REST refuses it at its parameter check instead).
        seq = min(after, SEQUENCE_MAX)
        # Listening before the first read: a wake-up that comes while a read is under way is kept, so after a
        # batch of events the watcher can wait straight away (one store read per event, not three).
        with self.hub.listen(job_id) as wakeups:
            while True:
                events = await asyncio.to_thread(self.store.events_after, job_id, seq)
                for event in events:
                    seq = event.sequence
                    yield event
                    if event.type in TERMINAL_EVENTS:
                        return
                if not events:
                    try:
                        job = await asyncio.to_thread(self.store.get, job_id)
                    except NotFound:
                        return
                    if job.done and not await asyncio.to_thread(self.store.events_after, job_id, seq):
                        return
                await wakeups.wait(WATCH_POLL_S)

    # -- change ------------------------------------------------------------------------------------------------------
    async def cancel(self, tenant: str, job_id: str, reason: str = "cancelled by the client") -> pb.Job:
        job = self.get_job(tenant, job_id)
        if job.done:
            raise ServiceError(
                "FAILED_PRECONDITION",
                f"job {job_id} already ended ({pb.JobState.Name(job.state)}); nothing to cancel",
                "JOB_ENDED",
            )
        if self.dispatcher.cancel(job_id, reason):
            # The process is killed; the dispatcher records CANCELLED once it has reaped it (milliseconds).
            deadline = time.monotonic() + 30.0
            while not job.done and time.monotonic() < deadline:
                await self.hub.wait(job_id, 0.05)
                job = self.store.get(job_id)
            return job
        # Queued (or between dequeue and spawn: the dispatcher checks for this after spawning).
        job, _ = record_change(
            self.store, self.hub, self.metrics, job_id, lambda j: None if j.done else transitions.cancelled(j, reason)
        )
        return job

    async def delete(self, tenant: str, job_id: str) -> None:
        job = self.get_job(tenant, job_id)
        if job.state in ACTIVE_STATES and not job.done:
            await self.cancel(tenant, job_id, "deleted by the client")
        self.store.delete(job_id)
        self.hub.notify(job_id)
        self.dispatcher.forget(job_id)
        await asyncio.to_thread(self._drop_blobs, job)

    def _drop_blobs(self, job: pb.Job) -> None:
        """Delete the deleted job's blobs that no other job uses (indexed lookups, no table scan). Report files
        are shared exactly when the bundle is (a cached job copies its report), so they go with the bundle."""
        if job.asset_sha256 and not self._in_use(job.asset_sha256):
            self.blobs.delete(job.asset_sha256)
        if job.bundle.sha256 and not self._in_use(job.bundle.sha256):
            self.blobs.delete(job.bundle.sha256)
            for f in job.report_files:
                self.blobs.delete(f.sha256)
        elif job.spec.dry_run:  # its report names the job (worker/jobs/runner.py), so no other job has that blob
            for f in job.report_files:
                self.blobs.delete(f.sha256)

    def _in_use(self, digest: str) -> bool:
        return digest in self._pending_digests or self.store.blob_in_use(digest)

    # -- bundle and report -------------------------------------------------------------------------------------------
    def bundle_info(self, tenant: str, job_id: str) -> pb.BundleInfo:
        job = self.get_job(tenant, job_id)
        if job.spec.dry_run:
            raise ServiceError(
                "FAILED_PRECONDITION",
                f"job {job_id} is a dry run (spec.dry_run): it makes an import report (GetReport), never a bundle",
                "DRY_RUN_HAS_NO_BUNDLE",
            )
        if job.state != pb.SUCCEEDED:
            raise ServiceError(
                "FAILED_PRECONDITION",
                f"job {job_id} is {pb.JobState.Name(job.state)}; the bundle exists once it SUCCEEDED",
                "BUNDLE_NOT_READY",
            )
        return job.bundle

    async def read_bundle(
        self, tenant: str, job_id: str, offset: int = 0, end: int | None = None, chunk: int = DOWNLOAD_CHUNK
    ) -> AsyncIterator[bytes]:
        info = self.bundle_info(tenant, job_id)
        stop = info.size if end is None else min(end, info.size)
        if offset > info.size:
            raise ServiceError("OUT_OF_RANGE", f"offset {offset} is past the bundle's {info.size} bytes", "BAD_OFFSET")
        pieces = self.blobs.iter_range(info.sha256, offset, stop, chunk)
        while True:
            data = await asyncio.to_thread(next, pieces, None)  # S3 reads block; keep the loop serving others
            if data is None:
                return
            self.metrics.download_bytes.inc(len(data))
            yield data

    def download_url(self, tenant: str, job_id: str) -> str | None:
        """A presigned URL of the bundle when the blob store can make one (S3), for clients that fetch directly."""
        info = self.bundle_info(tenant, job_id)
        filename = scene_mode.result_filename(job_id, info)
        return self.blobs.download_url(info.sha256, filename, self.config.presign_expiry_s)

    def report_image(self, tenant: str, job_id: str, name: str) -> tuple[str, bytes] | None:
        return report_image(self.blobs, self.get_job(tenant, job_id), name)

    def report(self, tenant: str, job_id: str, with_images: bool = True) -> StoredReport:
        report = load_report(self.blobs, self.get_job(tenant, job_id), with_images)
        if report is None:
            raise ServiceError(
                "NOT_FOUND", f"job {job_id} has no report (reports exist for succeeded jobs)", "REPORT_NOT_FOUND"
            )
        return report

    # -- followers ---------------------------------------------------------------------------------------------------
    async def _follow_loop(self) -> None:
        while True:
            await asyncio.sleep(RESOLVE_INTERVAL_S)
            try:
                for job_id in await asyncio.to_thread(resolve_followers, self.store, self.blobs, self._change):
                    self.dispatcher.submit(job_id)
            except asyncio.CancelledError:
                raise
            except Exception:  # the database may be briefly away: try again next round
                log.warning("settling jobs that wait for identical ones failed", exc_info=True)

    def _change(self, job_id: str, mutate) -> pb.JobEvent | None:
        return record_change(self.store, self.hub, self.metrics, job_id, mutate)[1]

    # -- retention ---------------------------------------------------------------------------------------------------
    async def _cleanup_loop(self) -> None:
        while True:
            await asyncio.sleep(self.config.cleanup_interval_s)
            await asyncio.to_thread(self.cleanup)

    def cleanup(self, now: float | None = None) -> int:
        """Delete jobs that ended more than ``retention_s`` ago, then every blob nothing references (and that is
        older than ``blob_grace_s``, so an upload about to be registered by any replica is safe)."""
        now = time.time() if now is None else now
        expired = self.store.ended_before(now - self.config.retention_s)
        for job_id in expired:
            self.store.delete(job_id)
            self.dispatcher.forget(job_id)
        referenced = self.store.referenced_blobs() | set(self._pending_digests)
        for digest in list(self.blobs.digests()):
            if digest not in referenced and self.blobs.modified(digest) < now - self.config.blob_grace_s:
                self.blobs.delete(digest)
        return len(expired)


def parse_filter(text: str) -> tuple[list[int], dict[str, str]]:
    """ "state=RUNNING,QUEUED label.shot=sq010" -> ([RUNNING, QUEUED], {"shot": "sq010"})."""
    states: list[int] = []
    labels: dict[str, str] = {}
    for term in text.split():
        key, sep, value = term.partition("=")
        if not sep or not value:
            raise invalid(f"filter term {term!r} is not key=value", "BAD_FILTER", "filter")
        if key == "state":
            for name in value.split(","):
                try:
                    states.append(pb.JobState.Value(name.upper()))
                except ValueError:
                    raise invalid(
                        f"unknown state {name!r} in filter; use QUEUED, RUNNING, SUCCEEDED, FAILED or CANCELLED",
                        "BAD_FILTER",
                        "filter",
                    ) from None
        elif key.startswith("label.") and len(key) > 6:
            labels[key[6:]] = value
        else:
            raise invalid(f"unknown filter key {key!r}; use state=... or label.<key>=...", "BAD_FILTER", "filter")
    return states, labels
