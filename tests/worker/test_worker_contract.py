"""The worker contract's encodings (``nbvh.proto.worker``): what a Celery task and a stream entry carry, and
the unpacking limits a task hands a worker."""

from __future__ import annotations

import json

import pytest

from nbvh.proto import worker as wire
from nbvh.proto.nbvh.v1 import service_pb2 as pb
from nbvh.worker.intake import PackageLimits
from nbvh.worker.jobs.limits import limits_fields, limits_message


def test_a_task_travels_as_a_json_object_with_the_proto_field_names():
    task = wire.RunTask(
        job_id="j",
        run_id="1-ab",
        spec=pb.JobSpec(preset="tiny", steps=40),
        filename="a.glb",
        asset_url="file:///a",
        asset_sha256="0" * 64,
        result_urls={wire.BUNDLE_NAME: "file:///b"},
        limits=limits_message(PackageLimits()),
        preview=True,
        timeout_s=60.0,
    )
    message = json.loads(json.dumps(wire.task_message(task)))  # what Celery's JSON serializer does to it
    assert message["run_id"] == "1-ab" and message["spec"]["preset"] == "tiny"
    assert wire.task_from_message(message) == task


def test_a_task_with_fields_this_worker_does_not_know_is_refused():
    message = wire.task_message(wire.RunTask(job_id="j", run_id="1-ab"))
    with pytest.raises(Exception, match="no_such_field"):
        wire.task_from_message({**message, "no_such_field": 1})


def test_a_stream_entry_holds_the_event_and_its_ids_in_plain_fields():
    event = wire.RunEvent(job_id="j", run_id="1-ab", worker="w0", progress=pb.TrainingProgress(step=3))
    event.time.GetCurrentTime()
    entry = wire.event_entry(event)
    assert (entry["job_id"], entry["run_id"], entry["worker"]) == (b"j", b"1-ab", b"w0")
    decoded = wire.event_from_entry({k.encode(): v for k, v in entry.items()})
    assert decoded == event and wire.kind(decoded) == "progress"


def test_limits_round_trip_and_unset_ones_keep_the_defaults():
    limits = PackageLimits(max_files=7, max_compression_ratio=50.0)
    assert PackageLimits(**limits_fields(limits_message(limits))) == limits
    assert PackageLimits(**limits_fields(wire.UnpackLimits(max_files=3))) == PackageLimits(max_files=3)
