"""Every malformed upload of a corpus gets a clear error while a good job running beside it finishes.

One real server (two worker slots, small limits) for the module. A good job is submitted first; once it is
training, every case of ``malformed_corpus.CASES`` is submitted over each of its surfaces: gRPC through
``nbvh.client.Client`` (or a raw stub where the header itself must lie), REST with the raw body and REST
multipart. Rejected uploads must answer INVALID_ARGUMENT / 400 problem+json with the exact reason and a message
naming the culprit, and leave no job and no blob behind. Uploads that only the worker can judge (a zip whose
headers lie, references leaving the asset folder) are acknowledged and must end FAILED with the exact error code,
next to the good job, which must still succeed with a bundle that downloads and opens.
"""

from __future__ import annotations

import collections
import hashlib
import json
import re
import socket
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import grpc
import httpx
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from malformed_corpus import CASES, GOOD_BYTES_CASE_ID, MAX_FILES, MAX_UNPACKED, MAX_UPLOAD, Case, glb_bytes

from nbvh.client import ApiError, Client
from nbvh.client.api.errors import from_rpc_error
from nbvh.client.api.sync_client import channel_options
from nbvh.client.api.upload import make_spec
from nbvh.proto.nbvh.v1 import service_pb2 as pb
from nbvh.proto.nbvh.v1 import service_pb2_grpc as pb_grpc
from nbvh.server.app import BackgroundServer
from tests.support.assets import write_test_glb
from tests.support.service import fast_config

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]

GOOD_STEPS = 1500  # about 15 s of training on one thread, three times what submitting the corpus takes
BAD_SPEC = dict(preset="tiny", steps=40)
CHUNK = 64 << 10
TERMINAL = {pb.EVENT_DONE, pb.EVENT_FAILED, pb.EVENT_CANCELLED}


# --- submitting -------------------------------------------------------------------------------------------------


@dataclass
class Outcome:
    """What one submission of one case over one surface got back."""

    case: Case
    surface: str
    digest: str
    status: Any = None
    """gRPC status name ("OK" when acknowledged), the HTTP status code, or None when no answer came."""
    reason: str = ""
    message: str = ""
    fields: list[tuple[str, str]] = field(default_factory=list)
    job_id: str = ""
    content_type: str = ""
    body: dict = field(default_factory=dict)

    @property
    def rest(self) -> bool:
        return self.surface.startswith("rest")


@dataclass
class Campaign:
    endpoints: Any
    server: BackgroundServer
    data_dir: Path
    client: Client
    http: httpx.Client
    good: pb.Job
    good_while_submitting: pb.Job
    submit_seconds: float
    outcomes: dict[tuple[str, str], Outcome]
    deleted: list[str] = field(default_factory=list)

    def blob_exists(self, digest: str) -> bool:
        return (self.data_dir / "blobs" / digest[:2] / digest).is_file()

    def accepted(self) -> list[Outcome]:
        return [o for o in self.outcomes.values() if o.case.accepted]


def _from_api_error(o: Outcome, err: ApiError) -> Outcome:
    o.status, o.reason, o.message, o.fields = err.status, err.reason, err.message, list(err.field_violations)
    return o


def _from_response(o: Outcome, r: httpx.Response) -> Outcome:
    o.status, o.content_type = r.status_code, r.headers.get("content-type", "")
    o.body = r.json()
    if r.status_code == 201:
        o.job_id = o.body["id"]
    else:
        o.reason, o.message = o.body.get("code", ""), o.body.get("detail", "")
        o.fields = [(p["name"], p["reason"]) for p in o.body.get("invalid_params", [])]
    return o


def _stub_submit(c: _Ctx, o: Outcome, data: bytes, *, size: int = 0, sha256: str = "") -> Outcome:
    case = o.case
    header = pb.UploadHeader(
        spec=make_spec(**BAD_SPEC), filename=case.filename, root_file=case.root_file, size=size, sha256=sha256
    )
    requests = [pb.CreateJobRequest(header=header)] + [
        pb.CreateJobRequest(chunk=data[i : i + CHUNK]) for i in range(0, len(data), CHUNK)
    ]
    try:
        job = c.stub.CreateJob(iter(requests), timeout=60)
    except grpc.RpcError as exc:
        return _from_api_error(o, from_rpc_error(exc))
    o.status, o.job_id = "OK", job.id
    return o


def _rest_params(case: Case, **extra: str) -> dict[str, str]:
    params = {"filename": case.filename, "spec": json.dumps(BAD_SPEC), **extra}
    if case.root_file:
        params["root_file"] = case.root_file
    return params


def _interrupted(c: _Ctx, o: Outcome, data: bytes) -> Outcome:
    """Announce the whole body, send half of it, then stop sending (as a client that crashed or lost its link)."""
    host, port = c.endpoints.http_url.rsplit("/", 1)[1].rsplit(":", 1)
    head = (
        f"POST /v1/jobs?filename={o.case.filename} HTTP/1.1\r\nHost: {host}\r\nContent-Length: {len(data)}\r\n"
        "Content-Type: application/octet-stream\r\n\r\n"
    ).encode()
    with socket.create_connection((host, int(port)), timeout=30) as sock:
        sock.sendall(head + data[: len(data) // 2])
        sock.shutdown(socket.SHUT_WR)
        answer = b""
        while chunk := sock.recv(65536):
            answer += chunk
    o.message = answer.decode("latin-1")
    o.status = int(answer.split(b" ")[1]) if answer.startswith(b"HTTP/") else None
    return o


@dataclass
class _Ctx:
    endpoints: Any
    client: Client
    http: httpx.Client
    stub: pb_grpc.CompressionServiceStub
    files: Path


def submit(c: _Ctx, case: Case, data: bytes, surface: str) -> Outcome:
    o = Outcome(case, surface, hashlib.sha256(data).hexdigest())
    if surface == "grpc":
        path = c.files / case.id / case.filename
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)
        try:
            job = c.client.submit(path, root_file=case.root_file, **BAD_SPEC)
        except ApiError as err:
            return _from_api_error(o, err)
        o.status, o.job_id = "OK", job.id
        return o
    if surface == "grpc-raw":
        return _stub_submit(c, o, data, size=len(data))
    if surface == "grpc-unannounced":
        return _stub_submit(c, o, data, size=0)
    if surface == "grpc-size-minus":
        return _stub_submit(c, o, data, size=len(data) // 2)
    if surface == "grpc-size-plus":
        return _stub_submit(c, o, data, size=len(data) + 1000)
    if surface == "grpc-bad-sha":
        return _stub_submit(c, o, data, size=len(data), sha256="0" * 64)
    if surface == "rest-raw":
        return _from_response(
            o,
            c.http.post(
                "/v1/jobs",
                params=_rest_params(case),
                content=data,
                headers={"content-type": "application/octet-stream"},
            ),
        )
    if surface == "rest-bad-sha":
        return _from_response(
            o,
            c.http.post(
                "/v1/jobs",
                params=_rest_params(case, sha256="0" * 64),
                content=data,
                headers={"content-type": "application/octet-stream"},
            ),
        )
    if surface == "rest-chunked":  # a generator body: Transfer-Encoding chunked, no Content-Length

        def body() -> Iterator[bytes]:
            for i in range(0, len(data), CHUNK):
                yield data[i : i + CHUNK]

        return _from_response(
            o,
            c.http.post(
                "/v1/jobs",
                params=_rest_params(case),
                content=body(),
                headers={"content-type": "application/octet-stream"},
            ),
        )
    if surface == "rest-multipart":
        form = {"spec": json.dumps(BAD_SPEC), **({"root_file": case.root_file} if case.root_file else {})}
        return _from_response(
            o, c.http.post("/v1/jobs", files={"file": (case.filename, data, "application/octet-stream")}, data=form)
        )
    if surface == "rest-interrupted":
        return _interrupted(c, o, data)
    raise AssertionError(f"unknown surface {surface}")


# --- the campaign: one server, one good job, the whole corpus beside it -----------------------------------------


def corpus_config(data_dir: Path):
    return fast_config(
        data_dir,
        workers=3,
        worker_threads=1,
        preview=False,
        max_upload_bytes=MAX_UPLOAD,
        max_unpacked_bytes=MAX_UNPACKED,
        max_archive_files=MAX_FILES,
    )


@pytest.fixture(scope="module")
def campaign(tmp_path_factory) -> Iterator[Campaign]:
    root = tmp_path_factory.mktemp("malformed")
    good_path = write_test_glb(root / "good.glb", seed=2024)
    # Every file is built before the good job starts, so that the submissions themselves are all that runs beside it.
    corpus = [(case, case.build()) for case in (*CASES, good_bytes_case(good_path.read_bytes))]
    server = BackgroundServer(corpus_config(root / "data"))
    t0 = time.monotonic()
    with (
        server as endpoints,
        Client(endpoints.grpc_target) as client,
        httpx.Client(base_url=endpoints.http_url, timeout=60) as http,
        grpc.insecure_channel(endpoints.grpc_target, channel_options()) as channel,
    ):
        good = client.submit(good_path, preset="tiny", steps=GOOD_STEPS, name="good")
        for event in client.watch(good.id):
            assert event.type not in TERMINAL, f"the good job ended before the corpus was sent: {event}"
            if event.type == pb.EVENT_PROGRESS:
                break  # it is training
        ctx = _Ctx(endpoints, client, http, pb_grpc.CompressionServiceStub(channel), root / "files")
        started = time.monotonic()
        print(f"good job training after {started - t0:.1f} s")
        outcomes = {
            (case.id, surface): submit(ctx, case, data, surface) for case, data in corpus for surface in case.surfaces
        }
        seconds = time.monotonic() - started
        print(f"{len(outcomes)} submissions in {seconds:.1f} s")
        yield Campaign(endpoints, server, root / "data", client, http, good, client.get(good.id), seconds, outcomes)


def _params(cases, marks_for=lambda case: ()) -> list:
    return [
        pytest.param(case.id, surface, id=f"{case.id}-{surface}", marks=marks_for(case))
        for case in cases
        for surface in case.surfaces
    ]


def good_bytes_case(build) -> Case:
    """The good job's own upload again, with a root_file a single file cannot have: refused, and the refusal must
    not take the good job's (content-addressed, so shared) blob with it."""
    return Case(
        GOOD_BYTES_CASE_ID,
        "good.glb",
        build,
        "ASSET_ROOT_FILE_MISSING",
        ("'other.glb'", "not a .zip"),
        root_file="other.glb",
        shares_good_blob=True,
    )


REJECTED = [c for c in CASES if not c.accepted and c.reason] + [good_bytes_case(bytes)]
ACCEPTED = [c for c in CASES if c.accepted]


def _known_bug(case: Case):
    return (pytest.mark.xfail(strict=True, reason=case.known_bug),) if case.known_bug else ()


# --- rejected at submission -------------------------------------------------------------------------------------


@pytest.mark.parametrize("case_id, surface", _params(REJECTED, _known_bug))
def test_rejected_with_a_clear_error_and_nothing_kept(campaign, case_id, surface):
    o = campaign.outcomes[(case_id, surface)]
    case = o.case
    assert not o.job_id, f"{case_id} over {surface} was accepted as job {o.job_id}"

    # Nothing of it lingers: no job lists its upload, and the blob store does not hold it.
    holders = [j.id for j in campaign.client.list() if j.asset_sha256 == o.digest]
    if case.shares_good_blob:
        assert holders == [campaign.good.id] and campaign.blob_exists(o.digest), (
            "rejecting a copy of the good job's upload must keep the good job's blob"
        )
    else:
        assert holders == [] and not campaign.blob_exists(o.digest)

    # The answer: status, the offending field, a message naming the problem.
    if o.rest:
        assert o.status == 400, (o.status, o.body)
        assert o.content_type == "application/problem+json"
        assert o.body["status"] == 400 and o.body["type"] == f"https://nbvh.dev/problems/{o.reason.lower()}"
    else:
        assert o.status == "INVALID_ARGUMENT", (o.status, o.message)
    assert case.field in [name for name, _ in o.fields], o.fields
    for needle in case.needles:
        assert needle in o.message, (needle, o.message)
    if o.reason.startswith("ASSET_"):
        assert case.filename in o.message, "the message names the upload"
    assert o.reason == case.reason, o.message  # last, so that a known-bug case fails only on its reason


def test_interrupted_rest_upload_leaves_nothing(campaign):
    o = campaign.outcomes[("interrupted-upload", "rest-interrupted")]
    assert o.status != 201, o.message
    assert not campaign.blob_exists(o.digest)
    assert not [j.id for j in campaign.client.list() if j.asset_sha256 == o.digest]


# --- acknowledged, then failed by the worker ------------------------------------------------------------------


@pytest.mark.parametrize("case_id, surface", _params(ACCEPTED, _known_bug))
def test_accepted_then_failed_with_the_exact_code(campaign, case_id, surface):
    o = campaign.outcomes[(case_id, surface)]
    case = o.case
    assert o.job_id, f"refused at submission: {o.status} {o.reason}: {o.message}"
    if o.rest:
        assert o.status == 201 and o.body["state"] == "QUEUED", o.body
    job = campaign.client.wait(o.job_id)
    assert job.state == pb.FAILED and job.done, pb.JobState.Name(job.state)
    assert job.error.code == case.reason, job.error
    for needle in case.needles:
        assert needle in job.error.message, (needle, job.error.message)
    assert job.attempts == 1, "a bad asset is not retried"
    assert job.asset_sha256 == o.digest and not job.bundle.sha256
    events = list(campaign.client.watch(o.job_id))
    assert events[-1].type == pb.EVENT_FAILED
    if o.rest:
        got = campaign.http.get(f"/v1/jobs/{o.job_id}").json()
        assert got["state"] == "FAILED" and got["error"]["code"] == case.reason


@pytest.mark.parametrize("case_id, surface", _params(ACCEPTED, lambda c: ()))
def test_failed_job_folder_keeps_the_log_not_the_upload(campaign, case_id, surface):
    o = campaign.outcomes[(case_id, surface)]
    campaign.client.wait(o.job_id)
    folder = campaign.data_dir / "jobs" / o.job_id
    kept = sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*") if not p.is_dir())
    assert "worker.log" in kept
    assert [k for k in kept if k not in ("job.json", "worker.log")] == []


# --- messages ---------------------------------------------------------------------------------------------------


def test_rejection_names_the_upload_once(campaign):
    o = campaign.outcomes[("zip-slip", "grpc")]
    assert o.message.count("slip.zip") == 1, o.message


def test_failure_messages_do_not_reveal_server_paths(campaign):
    o = campaign.outcomes[("gltf-absolute-reference", "grpc")]
    message = campaign.client.wait(o.job_id).error.message
    assert str(campaign.data_dir.resolve()) not in message, message


# --- the good job, and the server, survived -------------------------------------------------------------------


def test_good_job_running_beside_the_corpus_succeeds(campaign, tmp_path):
    from nbvh.client.query import NeuralBVH

    during = campaign.good_while_submitting
    assert during.state == pb.RUNNING and not during.done, "the corpus must be sent while the good job trains"
    assert campaign.submit_seconds < 30
    good = campaign.client.wait(campaign.good.id)
    assert good.state == pb.SUCCEEDED, (good.error.code, good.error.message)
    assert good.attempts == 1 and good.progress.step == GOOD_STEPS
    # The failing workers really ran beside it, not after it.
    beside = [
        o
        for o in campaign.accepted()
        if campaign.client.get(o.job_id).start_time.ToNanoseconds() < good.end_time.ToNanoseconds()
    ]
    assert beside, "no failing job ran while the good one trained"

    bundle = campaign.client.download(good.id, tmp_path / "good.nbvh")
    assert hashlib.sha256(bundle.read_bytes()).hexdigest() == good.bundle.sha256
    assert bundle.stat().st_size == good.bundle.size
    assert NeuralBVH.open(bundle) is not None
    whole = campaign.http.get(f"/v1/jobs/{good.id}/bundle")
    assert whole.status_code == 200 and hashlib.sha256(whole.content).hexdigest() == good.bundle.sha256


def test_server_still_answers_health_checks(campaign):
    with grpc.insecure_channel(campaign.endpoints.grpc_target) as channel:
        health = health_pb2_grpc.HealthStub(channel)
        for name in ("", "nbvh.v1.CompressionService"):
            reply = health.Check(health_pb2.HealthCheckRequest(service=name), timeout=10)
            assert reply.status == health_pb2.HealthCheckResponse.SERVING
    assert campaign.http.get("/healthz").json() == {"status": "ok"}
    ready = campaign.http.get("/readyz")
    assert ready.status_code == 200 and ready.json() == {"status": "ready"}


def test_nothing_of_the_rejected_uploads_lingers(campaign):
    for o in campaign.accepted():
        campaign.client.wait(o.job_id)
    campaign.client.wait(campaign.good.id)
    core = campaign.server.server.core
    blobs = campaign.data_dir / "blobs"
    assert sorted(p.name for p in blobs.glob(".incoming-*")) == [], "a partial upload was left in the blob store"
    assert list((campaign.data_dir / "incoming").iterdir()) == [], "an upload spool file was left behind"

    # Jobs: the good one and the acknowledged bad ones, nothing else.
    accepted_ids = {o.job_id for o in campaign.accepted()}
    assert {j.id for j in campaign.client.list()} == accepted_ids | {campaign.good.id}
    # Blobs: exactly what those jobs (and the good job's report) reference.
    good = campaign.client.get(campaign.good.id)
    expected = (
        {good.asset_sha256, good.bundle.sha256}
        | {o.digest for o in campaign.accepted()}
        | {f.sha256 for f in good.report_files}
    )
    assert set(core.blobs.digests()) == expected
    # Job folders: only acknowledged jobs ever get one (the good job's went when it succeeded).
    folders = {p.name for p in (campaign.data_dir / "jobs").iterdir()}
    assert folders <= accepted_ids, folders - accepted_ids
    assert not list((campaign.data_dir / "jobs").rglob("*.partial")), "an unpack left its temporary folder"

    # Every refusal was counted under its reason.
    counted = collections.Counter()
    for line in campaign.http.get("/metrics").text.splitlines():
        m = re.match(r'nbvh_uploads_rejected_total\{code="([A-Z_]+)"\} ([0-9.]+)', line)
        if m:
            counted[m.group(1)] = int(float(m.group(2)))
    refused = collections.Counter(o.reason for o in campaign.outcomes.values() if not o.case.accepted and o.reason)
    assert counted == refused


def test_deleting_a_failed_job_removes_its_upload(campaign):
    for o in campaign.accepted():
        campaign.client.wait(o.job_id)
        campaign.client.delete(o.job_id)
        campaign.deleted.append(o.job_id)
        with pytest.raises(ApiError) as err:
            campaign.client.get(o.job_id)
        assert err.value.status == "NOT_FOUND"
    for o in campaign.accepted():
        assert not campaign.blob_exists(o.digest), o.case.id
    good = campaign.client.get(campaign.good.id)
    assert campaign.blob_exists(good.asset_sha256) and campaign.blob_exists(good.bundle.sha256)


def test_deleted_jobs_leave_no_folder(campaign):
    assert campaign.deleted, "runs after test_deleting_a_failed_job_removes_its_upload"
    left = [job_id for job_id in campaign.deleted if (campaign.data_dir / "jobs" / job_id).exists()]
    assert left == []


# --- a rejected upload must not take a concurrent good upload's blob with it --------------------------------------


def test_rejected_duplicate_keeps_a_concurrent_uploads_blob(tmp_path, monkeypatch):
    import nbvh.server.core as core_module

    real = core_module.inspect_upload
    inspecting, released = threading.Event(), threading.Event()

    def held_inspect(path, filename, root_file="", limits=None):
        if filename == "same.glb" and not root_file:  # the valid upload: held between "blob committed" and
            inspecting.set()  # "job registered" until the duplicate has been refused
            released.wait(30)
        return real(path, filename, root_file, limits)

    monkeypatch.setattr(core_module, "inspect_upload", held_inspect)
    asset = tmp_path / "same.glb"
    asset.write_bytes(glb_bytes(99))
    with BackgroundServer(corpus_config(tmp_path / "data")) as endpoints, Client(endpoints.grpc_target) as client:
        result: dict[str, Any] = {}

        def submit_valid() -> None:
            try:
                result["job"] = client.submit(asset, **BAD_SPEC)
            except ApiError as err:
                result["error"] = err

        thread = threading.Thread(target=submit_valid)
        thread.start()
        assert inspecting.wait(30)
        try:
            with pytest.raises(ApiError) as err:  # the same bytes, with a root_file a single file cannot have
                client.submit(asset, root_file="other.glb", **BAD_SPEC)
            assert err.value.reason == "ASSET_ROOT_FILE_MISSING"
        finally:
            released.set()
        thread.join(30)
        if "job" in result:
            client.cancel(result["job"].id)
        assert "error" not in result, result.get("error")
        digest = hashlib.sha256(asset.read_bytes()).hexdigest()
        assert (tmp_path / "data" / "blobs" / digest[:2] / digest).is_file()
