"""Job store, blob store, state transitions and filters: fast, on real SQLite files and PostgreSQL databases
(``database_url``: every ``store`` test runs on both) and a real folder."""

from __future__ import annotations

import time

import pytest
import sqlalchemy as sa

from nbvh.proto.job_spec import SpecError, spec_key
from nbvh.proto.nbvh.v1 import service_pb2 as pb
from nbvh.server import transitions
from nbvh.server.core import ServiceError, parse_filter
from nbvh.server.store.blobs import BlobNotFound, LocalBlobStore
from nbvh.server.store.jobs import DuplicateRequest, NotFound, new_job_id, now_timestamp
from nbvh.worker.jobs.spec import spec_to_config


def make_job(tenant: str = "t", labels: dict | None = None) -> pb.Job:
    job = pb.Job(id=new_job_id(), tenant=tenant, asset_sha256="a" * 64, spec=pb.JobSpec(labels=labels or {}))
    job.create_time.CopyFrom(now_timestamp())
    return job


def test_job_and_its_events_are_written_together(store):
    job = make_job()
    store.create(job, "", "key", first_event=transitions.queued(job))
    job, event = store.update(job.id, transitions.started)
    assert (job.state, job.attempts, event.sequence, event.state) == (pb.RUNNING, 1, 2, pb.RUNNING)
    store.update(
        job.id, lambda j: transitions.progress(j, pb.TrainingProgress(step=5, total_steps=10, losses={"depth": 0.5}))
    )
    with pytest.raises(RuntimeError):  # a failing mutation writes neither the job nor an event
        store.update(job.id, lambda j: (setattr(j, "message", "lost"), (_ for _ in ()).throw(RuntimeError()))[1])
    assert store.get(job.id).message != "lost"
    events = store.events_after(job.id, 0)
    assert [e.sequence for e in events] == [1, 2, 3] and events[2].progress.losses["depth"] == 0.5
    assert [e.sequence for e in store.events_after(job.id, 2)] == [3]
    store.update(job.id, lambda j: transitions.succeeded(j, pb.BundleInfo(sha256="b" * 64, size=3)))
    assert store.blob_in_use("b" * 64) and store.blob_in_use("a" * 64) and not store.blob_in_use("c" * 64)
    with pytest.raises(transitions.InvalidTransition):
        store.update(job.id, lambda j: transitions.cancelled(j, "late"))
    with pytest.raises(NotFound):
        store.update("missing", transitions.started)


def test_list_filters_pages_and_tenants(store):
    ids = []
    for i in range(7):
        job = make_job("a", {"shot": "s1" if i % 2 else "s2"})
        store.create(job, "", f"k{i}", first_event=transitions.queued(job))
        ids.append(job.id)
        time.sleep(0.002)
    other = make_job("b")
    store.create(other, "", "kb", first_event=transitions.queued(other))
    store.update(ids[0], transitions.started)
    seen, token = [], ""
    while True:
        page, token = store.list("a", 3, token)
        seen += [j.id for j in page]
        if not token:
            break
    assert seen == ids[::-1]
    assert [j.id for j in store.list("a", 10, states=[pb.RUNNING])[0]] == [ids[0]]
    assert {j.id for j in store.list("a", 10, labels={"shot": "s1"})[0]} == set(ids[1::2])
    assert store.count_active("a") == 7 and store.count_active("b") == 1
    assert store.ids_in_states([pb.QUEUED])[:2] == ids[1:3]  # oldest first


def test_tokens_labels_retention_and_delete(store):
    job = make_job("a", {"shot": "s1"})
    job.asset_sha256 = "d" * 64
    store.create(job, "scene/root.usda", "key-1", first_event=transitions.queued(job))
    row = store.get_row(job.id)
    assert (row.root_file, row.cache_key, row.job.spec.labels["shot"]) == ("scene/root.usda", "key-1", "s1")
    store.update(job.id, transitions.started)
    done, _ = store.update(job.id, lambda j: transitions.succeeded(j, pb.BundleInfo(sha256="e" * 64, size=9)))
    assert store.find_succeeded("a", "key-1").id == job.id and store.find_succeeded("b", "key-1") is None
    assert store.referenced_blobs() == {"d" * 64, "e" * 64}
    end = done.end_time.ToNanoseconds() / 1e9
    assert store.ended_before(end + 1) == [job.id] and store.ended_before(end - 1) == []
    store.delete(job.id)  # takes its labels and events with it
    assert store.events_after(job.id, 0) == [] and store.list("a", 10, labels={"shot": "s1"})[0] == []
    assert not store.blob_in_use("d" * 64)

    assert not store.has_tokens()
    store.add_token("tok1", "studio", "h" * 64, "ci")
    assert store.has_tokens() and store.token_tenant("h" * 64) == "studio"
    with pytest.raises(sa.exc.IntegrityError):  # a digest names one token
        store.add_token("tok2", "other", "h" * 64, "")
    assert store.revoke_token("tok1") and not store.revoke_token("tok1")
    assert store.token_tenant("h" * 64) is None and not store.has_tokens()
    assert [(t.id, t.tenant, t.revoked is not None) for t in store.tokens()] == [("tok1", "studio", True)]


def test_filter_parsing():
    assert parse_filter("state=RUNNING,queued label.shot=sq010") == ([pb.RUNNING, pb.QUEUED], {"shot": "sq010"})
    for bad in ("state=FLYING", "colour=red", "state", "label.=x"):
        with pytest.raises(ServiceError) as err:
            parse_filter(bad)
        assert err.value.reason == "BAD_FILTER"


def test_blob_store_is_atomic_and_content_addressed(tmp_path):
    blobs = LocalBlobStore(tmp_path / "blobs")
    with blobs.writer() as w:
        w.write(b"hello ")
        w.write(b"world")
        written = w.commit()
    assert written.size == 11 and blobs.open(written.digest).read() == b"hello world"
    assert blobs.local_path(written.digest).parent.name == written.digest[:2]
    with blobs.writer() as w:  # an aborted write leaves nothing behind
        w.write(b"partial")
    assert list(blobs.digests()) == [written.digest]
    assert not [p for p in (tmp_path / "blobs").iterdir() if p.name.startswith(".incoming")]
    (tmp_path / "blobs" / ".incoming-crash").write_bytes(b"x")  # left by a crash: swept on open
    LocalBlobStore(tmp_path / "blobs")
    assert not (tmp_path / "blobs" / ".incoming-crash").exists()
    with pytest.raises(BlobNotFound):
        blobs.open("0" * 64)
    with pytest.raises(BlobNotFound):
        blobs.local_path("../../etc/passwd")


def test_spec_to_config_and_cache_key():
    spec = pb.JobSpec(preset="tiny", steps=7, lods=2, table_log2=10, nodes=31, device=pb.DEVICE_CPU, max_bytes=1 << 20)
    config = spec_to_config(spec, threads=3)
    assert (
        config.preset,
        config.train.steps,
        config.cut.lods,
        config.model.grid.log2_table_size,
        config.cut.target_nodes,
        config.train.device,
        config.train.threads,
        config.targets.max_bytes,
    ) == ("tiny", 7, 2, 10, 31, "cpu", 3, 1 << 20)
    assert spec_to_config(pb.JobSpec()).preset == "fast"
    named = pb.JobSpec(preset="fast", display_name="x", labels={"a": "b"})
    assert spec_key(named) == spec_key(pb.JobSpec()) != spec_key(pb.JobSpec(steps=3))
    for bad, field in (
        (pb.JobSpec(lods=9), "lods"),
        (pb.JobSpec(preset="x"), "preset"),
        (pb.JobSpec(max_bytes=10), "max_bytes"),
        (pb.JobSpec(labels={"a b": "c"}), "labels"),
        (pb.JobSpec(target_flip=2.0), "target_flip"),
    ):
        with pytest.raises(SpecError) as err:
            spec_to_config(bad)
        assert err.value.field == field


def test_late_worker_events_never_move_a_job_backwards():
    """Replicas apply one worker's events in parallel, so a stage or progress report can arrive late."""
    job = make_job()
    transitions.queued(job)
    transitions.started(job)
    assert transitions.stage(job, pb.STAGE_TRAINING) is not None
    assert transitions.progress(job, pb.TrainingProgress(step=30, total_steps=40)) is not None
    assert transitions.progress(job, pb.TrainingProgress(step=20, total_steps=40)) is None and job.progress.step == 30
    assert transitions.stage(job, pb.STAGE_EXPORTING) is not None
    assert (
        transitions.progress(job, pb.TrainingProgress(step=40, total_steps=40)) is None
        and job.stage == pb.STAGE_EXPORTING
    )
    assert transitions.stage(job, pb.STAGE_IMPORTING) is None and job.stage == pb.STAGE_EXPORTING
    transitions.retry(job, "worker lost")
    transitions.started(job)
    assert job.stage == pb.STAGE_IMPORTING and transitions.stage(job, pb.STAGE_BUILDING_BVH) is not None


def test_request_ids_are_unique_per_tenant(store):
    first = make_job("a")
    first.request_id = "req-1"
    store.create(first, "", "k", first_event=transitions.queued(first))
    clash = make_job("a")
    clash.request_id = "req-1"
    with pytest.raises(DuplicateRequest):
        store.create(clash, "", "k", first_event=transitions.queued(clash))
    with pytest.raises(NotFound):
        store.get(clash.id)  # nothing of the refused job was written
    elsewhere = make_job("b")
    elsewhere.request_id = "req-1"  # another tenant's ids are its own
    store.create(elsewhere, "", "k")
    for _ in range(2):  # jobs without a request id never collide
        store.create(make_job("a"), "", "k")
    assert store.find_by_request("a", "req-1").id == first.id and store.find_by_request("b", "req-1").id == elsewhere.id
    assert store.find_by_request("a", "req-2") is None
    store.delete(first.id)
    assert store.find_by_request("a", "req-1") is None
