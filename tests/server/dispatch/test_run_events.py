"""What a run's events do to its job: ``transitions.apply_run_event``, which both dispatchers apply, and the
``RunRecorder`` around it (run ids, events applied out of order, the retry's new run)."""

from __future__ import annotations

import pytest

from nbvh.proto import worker as wire
from nbvh.proto.nbvh.v1 import service_pb2 as pb
from nbvh.server import transitions
from nbvh.server.config import ServerConfig
from nbvh.server.dispatch import DispatchContext
from nbvh.server.dispatch.runs import RunRecorder, run_generation
from nbvh.server.events import EventHub
from nbvh.server.metrics import ServiceMetrics
from nbvh.server.store.blobs import LocalBlobStore
from nbvh.server.store.jobs import JobStore, new_job_id
from nbvh.worker.intake import PackageLimits

RULES = transitions.RunRules(max_attempts=2, job_timeout_s=60.0)
RUN = "1-abc"


def running_job(attempts: int = 1) -> pb.Job:
    job = pb.Job(id="j1", run_id=RUN, spec=pb.JobSpec(preset="tiny"))
    transitions.queued(job)
    transitions.started(job)
    job.attempts = attempts
    return job


def event(run_id: str = RUN, **kind) -> wire.RunEvent:
    return wire.RunEvent(job_id="j1", run_id=run_id, **kind)


def test_only_the_current_run_of_an_unfinished_job_counts():
    job = running_job()
    assert transitions.apply_run_event(job, event("0-old", failed=wire.RunFailed(code="X")), RULES) is None
    assert job.state == pb.RUNNING
    transitions.cancelled(job, "by the client")
    assert transitions.apply_run_event(job, event(failed=wire.RunFailed(code="X")), RULES) is None
    assert job.state == pb.CANCELLED and job.error.code == "CANCELLED"


def test_started_only_moves_a_queued_job():
    job = pb.Job(id="j1", run_id=RUN)
    transitions.queued(job)
    change = transitions.apply_run_event(job, event(started=wire.RunStarted()), RULES)
    assert change is not None and job.state == pb.RUNNING and job.attempts == 1
    assert transitions.apply_run_event(job, event(started=wire.RunStarted()), RULES) is None and job.attempts == 1


def test_stages_and_progress():
    job = running_job()
    training = wire.StageEntered(stage=pb.STAGE_TRAINING, message="training")
    assert transitions.apply_run_event(job, event(stage=training), RULES).type == pb.EVENT_STAGE
    step = pb.TrainingProgress(step=7, total_steps=40, losses={"depth": 0.25})
    change = transitions.apply_run_event(job, event(progress=step), RULES)
    assert change.type == pb.EVENT_PROGRESS and change.progress == step and job.progress == step
    inside = wire.StageEntered(stage=pb.STAGE_UNSPECIFIED, message="training (step 20: validation FLIP 0.1)")
    assert transitions.apply_run_event(job, event(stage=inside), RULES) is not None
    assert job.stage == pb.STAGE_TRAINING and job.message.startswith("training (step 20")


def test_done_records_the_bundle_and_the_report_files():
    job = running_job()
    bundle = pb.BundleInfo(size=10, sha256="b" * 64, cut_nodes=3, hit_agreement=0.9)
    done = wire.RunSucceeded(
        bundle=bundle,
        files=[
            wire.ResultFile(name=wire.BUNDLE_NAME, sha256="b" * 64, size=10),
            wire.ResultFile(name=wire.REPORT_NAME, sha256="m" * 64, size=5),
            wire.ResultFile(name=wire.PREVIEW_NAME, sha256="p" * 64, size=7),
        ],
    )
    change = transitions.apply_run_event(job, event(done=done), RULES)
    assert change.type == pb.EVENT_DONE and job.state == pb.SUCCEEDED and job.bundle == bundle
    assert [(f.name, f.media_type, f.size) for f in job.report_files] == [
        ("metrics.json", "application/json", 5),
        ("preview.png", "image/png", 7),
    ]


def test_failed_keeps_the_code_or_says_job_failed():
    job = running_job()
    transitions.apply_run_event(job, event(failed=wire.RunFailed(code="ASSET_TRUNCATED", message="cut")), RULES)
    assert (job.state, job.error.code, job.error.message) == (pb.FAILED, "ASSET_TRUNCATED", "cut")
    other = running_job()
    transitions.apply_run_event(other, event(failed=wire.RunFailed()), RULES)
    assert other.error.code == "JOB_FAILED"


@pytest.mark.parametrize(
    "reason, state, code",
    [
        (wire.STOP_CANCEL, pb.CANCELLED, "CANCELLED"),
        (wire.STOP_TIMEOUT, pb.FAILED, "TIMEOUT"),
        (wire.STOP_SHUTDOWN, pb.QUEUED, ""),
    ],
)
def test_a_stopped_run(reason, state, code):
    job = running_job()
    change = transitions.apply_run_event(job, event(stopped=wire.RunStopped(reason=reason, message="no need")), RULES)
    assert change is not None and job.state == state and job.error.code == code
    if reason == wire.STOP_CANCEL:
        assert job.error.message == "no need"
    if reason == wire.STOP_TIMEOUT:
        assert "60 s" in job.error.message
    if reason == wire.STOP_SHUTDOWN:
        assert job.attempts == 0  # the server stopped it: that run does not count


def test_a_superseded_run_changes_nothing():
    job = running_job()
    stop = wire.RunStopped(reason=wire.STOP_SUPERSEDED)
    assert transitions.apply_run_event(job, event(stopped=stop), RULES) is None and job.state == pb.RUNNING


def test_a_crashed_run_is_retried_until_the_last_attempt():
    crash = wire.RunCrashed(reason="the job process was killed by signal SIGKILL", log_tail="Killed")
    job = running_job(attempts=1)
    change = transitions.apply_run_event(job, event(crashed=crash), RULES)
    assert change.type == pb.EVENT_RETRY and job.state == pb.QUEUED and "SIGKILL" in job.message
    last = running_job(attempts=2)
    transitions.apply_run_event(last, event(crashed=crash), RULES)
    assert last.state == pb.FAILED and last.error.code == "WORKER_CRASHED"
    assert "SIGKILL (2 times" in last.error.message and last.error.message.endswith("last log lines:\nKilled")


def test_an_event_kind_this_server_does_not_know_changes_nothing():
    job = running_job()
    assert transitions.apply_run_event(job, event(), RULES) is None and job.state == pb.RUNNING


# -- RunRecorder: the store side --------------------------------------------------------------------------------
@pytest.fixture
def recorder(tmp_path):
    store = JobStore(f"sqlite:///{tmp_path / 'jobs.sqlite'}")
    context = DispatchContext(
        store,
        LocalBlobStore(tmp_path / "blobs"),
        EventHub(),
        ServiceMetrics(),
        ServerConfig(data_dir=tmp_path, max_attempts=2),
        PackageLimits(),
    )
    yield RunRecorder(context)
    store.close()


def queued(recorder: RunRecorder, run_id: str = "") -> str:
    job = pb.Job(id=new_job_id(), tenant="t", run_id=run_id, spec=pb.JobSpec(preset="tiny"))
    job.create_time.GetCurrentTime()
    recorder.context.store.create(job, "", "key", first_event=transitions.queued(job))
    return job.id


def test_begin_gives_each_run_a_later_id(recorder):
    job_id = queued(recorder)
    job, change = recorder.begin(job_id)
    assert change is not None and job.state == pb.RUNNING and run_generation(job.run_id) == 1
    assert recorder.begin(job_id)[1] is None  # no longer queued
    crash = wire.RunEvent(job_id=job_id, run_id=job.run_id, crashed=wire.RunCrashed(reason="gone"))
    assert recorder.apply(crash)[0].state == pb.QUEUED
    again, _ = recorder.begin(job_id)
    assert run_generation(again.run_id) == 2 and again.attempts == 2
    samples = {s.name: s.value for s in recorder.context.metrics.submit_to_start.collect()[0].samples}
    assert samples["nbvh_submit_to_start_seconds_count"] == 2  # each start is observed


def test_an_event_that_overtakes_started_starts_the_run_first(recorder):
    job_id = queued(recorder, run_id="1-x")
    stage = wire.StageEntered(stage=pb.STAGE_BUILDING_BVH, message="building_bvh")
    job, change = recorder.apply(wire.RunEvent(job_id=job_id, run_id="1-x", stage=stage))
    assert job.state == pb.RUNNING and job.stage == pb.STAGE_BUILDING_BVH and change.type == pb.EVENT_STAGE
    late, change = recorder.apply(wire.RunEvent(job_id=job_id, run_id="1-x", started=wire.RunStarted()))
    assert change is None and late.attempts == 1
    types = [e.type for e in recorder.context.store.events_after(job_id, 0)]
    assert types == [pb.EVENT_QUEUED, pb.EVENT_STAGE, pb.EVENT_STAGE]


def test_a_retry_moves_to_the_run_id_given_in_the_same_change(recorder):
    job_id = queued(recorder, run_id="1-x")
    crash = wire.RunEvent(job_id=job_id, run_id="1-x", crashed=wire.RunCrashed(reason="gone"))
    job, change = recorder.apply(crash, retry_run="2-y")
    assert change.type == pb.EVENT_RETRY and job.state == pb.QUEUED and job.run_id == "2-y"
    # The old run's late events change nothing now.
    assert recorder.apply(wire.RunEvent(job_id=job_id, run_id="1-x", started=wire.RunStarted()))[1] is None
