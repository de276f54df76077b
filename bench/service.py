"""Service load check: N concurrent clients against a real ``nbvh-server serve`` process on loopback.

    python bench/service.py                                   # 20 clients, 1 worker slot, 20 MB uploads, 40 steps
    python bench/service.py --clients 8 --workers 2 --upload-mb 50
    python bench/service.py --upload-mb 0 --clients 10 --runners fresh,warm   # tiny-job throughput, both runners

Phase 1, upload throughput: every client uploads an asset of its own (``--upload-mb``, a random-vertex mesh as GLB,
so the bytes are incompressible and distinct) at the same moment, over gRPC (``Client.submit``: the client hashes
the file, streams 1 MiB chunks, the server hashes, fsyncs and sniffs it before acknowledging) and over REST
(raw-body ``POST /v1/jobs`` with ``sha256``, through httpx), alternating for ``--rounds`` rounds each; the round with
the median aggregate rate is reported. Per-client and aggregate MB/s, from the call to the acknowledgement. Phase 1
has a server of its own with no worker slots (``--workers 0``), so no worker process is spawned (and killed)
next to the uploads being measured; each phase-1 job is cancelled and deleted once acknowledged.

Phase 2, submit-to-start latency and job throughput: every client submits a small distinct asset (a sphere and a
box, moved by the client's seed, so no cache hit) with preset tiny, watches its events until the job ends,
downloads the bundle and checks its sha256 against the job record. With fewer worker slots than clients the jobs
queue; besides the submit-to-start distribution this reports the dispatch gap (a job's start minus the later of
its acknowledgement and the most recent job end before it: the time a free slot and a waiting job spend apart)
and the worker boot (the dispatcher's start event to the worker process's first event: interpreter + imports).

``--runners`` (default ``warm``) says how the server starts each job's process: ``warm``, forked from the fork server
that imported torch and the engine when the server started (the default of ``nbvh-server``), or ``fresh``, a new
``nbvh-worker run-job`` interpreter per job (``--no-warm-runner``). With several, phase 2 runs once per entry, in
that order, each on a server of its own with the same assets, and a last line gives the jobs/minute ratios to the
first; the results JSON then holds one ``phase2`` entry per run.

Each client is a process of its own: gRPC channels in one process share one HTTP/2 connection (the global
subchannel pool), which is not what N machines do. All times are wall-clock seconds on this one machine, so the
server's timestamps and the clients' compare directly.

With the defaults this takes about 2 minutes on 2 shared cores, most of it the 20 tiny jobs queued on one slot
(about 3.3 s each with the warm runner; 6.9 s with ``--runners fresh``, 2.8 s of that the interpreter starting and
importing); ``--clients 5`` is a one-minute check. ``--upload-mb 0 --clients 10 --runners fresh,warm`` measured
8.7 and 18.1 jobs/minute (2.1x) on 2 cores shared with another benchmark.

Prints tables, writes bench/results/service.json and bench/results/service_timeline.png (queued / booting /
running bar per job). Exits 1 when any job did not succeed, was served from the cache, or a bundle's sha256
does not match; 2 when the server or a client failed.

Distributed mode (Celery workers, Redis, PostgreSQL, MinIO): ``--distributed`` runs phase 2 only, the same
``--clients`` assets in each of these configurations, one after the other (``--embedded-last`` moves the first
to the end):

    python bench/service.py --distributed                     # embedded 1 slot, then 1 and 2 workers; 20 jobs each
    python bench/service.py --distributed --clients 4 --workers-list 2 --no-embedded     # a one-minute check

* embedded, 1 slot: ``nbvh-server --workers 1 --worker-threads 1`` as above (SQLite, local blobs), the baseline;
* distributed, N workers, for each N of ``--workers-list`` (default 1,2): Redis, MinIO (one bucket) and PostgreSQL
  (durable settings) started by ``bench/cluster.py``, ``--replicas`` (default 2) ``nbvh-server`` replicas on a fresh
  database and blob prefix per N, and N ``nbvh-worker serve --queues cpu --threads 1`` processes, started and ready
  (Celery's "ready.") before the clients are released. Client i submits to replica i mod R, and watches and
  downloads through it.

Besides the phase-2 figures, a distributed run reads the workers' own events from the ``nbvh:events`` stream (worker
clock; one machine, so every clock is the same): which worker ran each job, the dispatch gap on the worker's clock
(its "done" to its next "started": the job records' end_time is stamped later, once a replica adopted the results
from S3, so start_time minus the previous end_time is often negative), the worker boot including the asset download,
and each event's path worker -> replica applying it -> watcher, with a count of worker events the watcher never got
or got out of the worker's order. For every configuration, CPU seconds from /proc, from the release to the last
download: per job by part (servers, workers with their job processes, PostgreSQL + Redis + MinIO, clients) and the
share of the machine's CPUs that processes outside this bench used meanwhile (other sessions on a shared machine;
the load average before and after each run is recorded too). Timings from configurations that ran while other
processes took a different share of the CPUs do not compare directly: look at that row first.

With the defaults this took 6 to 7 minutes on 2 shared cores (about 2 minutes per configuration; starting the
cluster takes seconds). Prints one table (a column per configuration, jobs/minute ratios to the first), writes
bench/results/service_distributed.json and one timeline PNG per configuration
(service_distributed_timeline_<configuration>.png, each job's worker on its label). Exits 1 when any job did not
succeed, was served from the cache, ran more than once or a bundle's sha256 does not match; 2 when a part failed
or a binary is missing (redis-server, minio, PostgreSQL: see bench/cluster.py). Every process and folder it starts
is stopped and removed at the end, also on Ctrl-C, SIGTERM or SIGHUP.
"""

from __future__ import annotations

import argparse
import hashlib
import itertools
import json
import multiprocessing as mp
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results"
REPO = Path(__file__).resolve().parents[1]
MB = 1e6
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))  # for tests.support, the harnesses the tests use too

from tests.support.assets import write_test_glb  # noqa: E402
from tests.support.processes import MissingBinary  # noqa: E402
from tests.support.service import ServerProcess  # noqa: E402


# -- assets -----------------------------------------------------------------------------------------------------------
def write_noise_glb(path: Path, size_bytes: int, seed: int) -> int:
    """A mesh of random vertices and random faces, about ``size_bytes`` as GLB (float32 positions, uint32 indices:
    18 bytes per face at two faces per vertex). Random bits do not compress, and each seed gives other bytes."""
    import trimesh

    rng = np.random.default_rng(seed)
    faces = max(2, int(size_bytes / 18))
    verts = max(3, faces // 2)
    mesh = trimesh.Trimesh(
        rng.standard_normal((verts, 3)).astype(np.float32),
        rng.integers(0, verts, (faces, 3)).astype(np.uint32),
        process=False,
    )
    mesh.export(path)
    return path.stat().st_size


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(1 << 20):
            h.update(block)
    return h.hexdigest()


# -- the server ---------------------------------------------------------------------------------------------------
RUNNER_FLAGS = {"warm": "--warm-runner", "fresh": "--no-warm-runner"}
"""``--runners`` entries -> the ``nbvh-server serve`` flag that picks how job processes start."""


def server_process(folder: Path, workers: int, runner: str = "warm") -> ServerProcess:
    """``nbvh-server serve`` on a data folder in ``folder`` (not started): ``workers`` slots of one thread each, no
    limit on a tenant's active jobs, job processes started by ``runner``."""
    return ServerProcess(
        folder / "data",
        "--workers",
        str(workers),
        "--worker-threads",
        "1",
        "--max-active-jobs-per-tenant",
        "100000",
        RUNNER_FLAGS[runner],
    )


# -- client processes (module level: they are spawned) ---------------------------------------------------------------
def _client_main(kind: str, index: int, args: dict, barrier, results) -> None:
    try:
        fn = {"upload": _uploads, "job": _job}[kind]
        results.put(fn(index, barrier, **args))
    except Exception as exc:  # reported to the parent, which fails the run
        import traceback

        results.put({"index": index, "error": f"{type(exc).__name__}: {exc}", "traceback": traceback.format_exc()})
        try:
            barrier.abort()
        except Exception:
            pass


def _uploads(index: int, barrier, target: str, url: str, asset: str, steps: int, plan: list[str]) -> dict:
    """One upload per entry of ``plan`` ("grpc" / "rest"), each released with all other clients' by the barrier."""
    import httpx

    from nbvh.client import ApiError, Client

    rounds = []
    spec = json.dumps({"preset": "tiny", "steps": steps})
    with Client(target) as client, httpx.Client(base_url=url, timeout=600) as http:
        list(client.list(page_size=1))  # both connections open before the clock starts
        http.get("/healthz").raise_for_status()
        for step, surface in enumerate(plan):
            barrier.wait()
            if surface == "grpc":
                sent: list[tuple[float, int]] = []
                t0 = time.time()
                job = client.submit(
                    asset,
                    preset="tiny",
                    steps=steps,
                    on_upload=lambda n, _total, sent=sent: sent.append((time.time(), n)),
                )
                t1 = time.time()
                attempts = job.attempts
                try:
                    attempts = client.cancel(job.id).attempts
                except ApiError:
                    pass
                client.delete(job.id)
                row = {
                    "job": job.id,
                    "bytes": job.asset_size,
                    "asset_sha256": job.asset_sha256,
                    "t_first_chunk_sent": sent[0][0] if sent else t0,
                    "t_last_chunk_sent": sent[-1][0] if sent else t1,
                }
            else:
                t0 = time.time()
                digest = file_sha256(Path(asset))  # what the gRPC client does too, so both do the same work
                with open(asset, "rb") as f:
                    response = http.post(
                        "/v1/jobs",
                        content=f,
                        headers={"content-type": "application/octet-stream"},
                        params={"filename": Path(asset).name, "spec": spec, "sha256": digest},
                    )
                t1 = time.time()
                response.raise_for_status()
                job = response.json()
                cancel = http.post(f"/v1/jobs/{job['id']}:cancel")
                attempts = int(cancel.json().get("attempts", 0)) if cancel.status_code == 200 else 0
                http.delete(f"/v1/jobs/{job['id']}").raise_for_status()
                row = {"job": job["id"], "bytes": int(job["asset_size"]), "asset_sha256": job["asset_sha256"]}
            rounds.append(
                {
                    "index": index,
                    "step": step,
                    "surface": surface,
                    "t_call": t0,
                    "t_ack": t1,
                    "worker_started": attempts > 0,
                    **row,
                }
            )
    return {"index": index, "rounds": rounds}


def _job(index: int, barrier, target: str, asset: str, steps: int, out_dir: str) -> dict:
    from nbvh.client import Client
    from nbvh.proto.nbvh.v1 import service_pb2 as pb

    seconds = lambda ts: ts.ToNanoseconds() / 1e9  # noqa: E731
    with Client(target) as client:
        list(client.list(page_size=1))
        barrier.wait()
        t0 = time.time()
        job = client.submit(asset, preset="tiny", steps=steps)
        t1 = time.time()
        events = []
        for e in client.watch(job.id):
            events.append(
                {
                    "seq": e.sequence,
                    "type": pb.EventType.Name(e.type),
                    "stage": pb.Stage.Name(e.stage),
                    "time": seconds(e.time),
                    "arrived": time.time(),
                    "message": e.message[:200],
                    "step": e.progress.step,
                }
            )
        t_end_seen = time.time()
        final = client.get(job.id)
        out = Path(out_dir) / f"client{index:02d}.nbvh"
        sha_ok, error = False, ""
        if final.state == pb.SUCCEEDED:
            try:
                client.download(job.id, out)  # checks the stream's sha256 itself
                sha_ok = file_sha256(out) == final.bundle.sha256
            except Exception as exc:
                error = f"download: {exc}"
        t_downloaded = time.time()
    return {
        "index": index,
        "job": job.id,
        "target": target,
        "run_id": final.run_id,
        "asset_bytes": final.asset_size,
        "state": pb.JobState.Name(final.state),
        "cached": final.cached,
        "attempts": final.attempts,
        "error": error or final.error.message,
        "bundle_bytes": final.bundle.size,
        "bundle_sha256": final.bundle.sha256,
        "sha256_ok": sha_ok,
        "t_call": t0,
        "t_ack": t1,
        "t_end_seen": t_end_seen,
        "t_downloaded": t_downloaded,
        "create_time": seconds(final.create_time),
        "start_time": seconds(final.start_time),
        "end_time": seconds(final.end_time),
        "watch_started": t1,
        "events": events,
    }


def run_clients(
    kind: str, per_client: list[dict], timeout: float, releases: int = 1, on_release=None
) -> tuple[list[float], list[dict]]:
    """Spawn one process per client, release them together ``releases`` times (each client waits on the barrier
    that often: a release happens once every client finished its previous step), return (release times, results
    by index). ``on_release()`` is called right after each release."""
    ctx = mp.get_context("spawn")
    barrier = ctx.Barrier(len(per_client) + 1)
    results = ctx.Queue()
    procs = [
        ctx.Process(target=_client_main, args=(kind, i, a, barrier, results), daemon=True)
        for i, a in enumerate(per_client)
    ]
    for p in procs:
        p.start()
    try:
        released = []
        deadline = time.monotonic() + timeout
        for step in range(releases):  # first: every client has imported, connected and is waiting
            barrier.wait(timeout=180 if step == 0 else max(1.0, deadline - time.monotonic()))
            released.append(time.time())
            if on_release is not None:
                on_release()
        out = []
        while len(out) < len(procs):
            try:
                out.append(results.get(timeout=max(0.1, deadline - time.monotonic())))
            except Exception:
                raise TimeoutError(
                    f"{kind}: {len(procs) - len(out)} clients did not finish in {timeout:.0f} s"
                ) from None
    except BaseException:  # Ctrl-C and SIGTERM (SystemExit) too: no client outlives the bench
        for p in procs:
            if p.is_alive():
                p.kill()
        for p in procs:
            p.join(timeout=10)
        try:
            while True:  # a client that failed before the barrier says why
                r = results.get_nowait()
                if "error" in r and "traceback" in r:
                    print(f"client {r['index']}: {r['traceback']}", file=sys.stderr)
        except Exception:
            pass
        raise
    for p in procs:
        p.join(timeout=30)
    failed = [r for r in out if "traceback" in r]
    if failed:
        raise RuntimeError(f"{kind}: {len(failed)} clients failed; first: {failed[0]['traceback']}")
    return released, sorted(out, key=lambda r: r["index"])


# -- analysis ----------------------------------------------------------------------------------------------------------
def dist(values) -> dict[str, float]:
    v = np.asarray([x for x in values if x is not None], dtype=float)
    if v.size == 0:
        return {"n": 0}
    return {
        "n": int(v.size),
        "min": float(v.min()),
        "p50": float(np.percentile(v, 50)),
        "p90": float(np.percentile(v, 90)),
        "max": float(v.max()),
        "mean": float(v.mean()),
    }


def upload_summary(surface: str, rounds: list[list[dict]], expected: dict[int, str]) -> dict:
    """The round with the median aggregate rate is the headline; every round's aggregate is kept."""
    summaries = [upload_round(surface, rows, expected) for rows in rounds]
    order = sorted(range(len(summaries)), key=lambda i: summaries[i]["aggregate_mb_per_s"])
    median = dict(summaries[order[len(order) // 2]])
    median["rounds"] = len(summaries)
    median["aggregate_mb_per_s_each_round"] = [x["aggregate_mb_per_s"] for x in summaries]
    median["digests_ok"] = all(x["digests_ok"] for x in summaries)
    median["workers_started"] = sum(x["workers_started"] for x in summaries)
    return median


def upload_round(surface: str, rows: list[dict], expected: dict[int, str]) -> dict:
    total = sum(r["bytes"] for r in rows)
    first = min(r["t_call"] for r in rows)
    last = max(r["t_ack"] for r in rows)
    for r in rows:
        r["seconds"] = r["t_ack"] - r["t_call"]
        r["mb_per_s"] = r["bytes"] / MB / r["seconds"]
        if "t_first_chunk_sent" in r:  # on_upload fires as gRPC takes each chunk from the request iterator
            r["before_first_chunk_s"] = r["t_first_chunk_sent"] - r["t_call"]  # the client's sha256 pass, header
            r["after_last_chunk_s"] = r["t_ack"] - r["t_last_chunk_sent"]  # drain, server fsync + sniff + register
        r["digest_ok"] = r["asset_sha256"] == expected[r["index"]]
    return {
        "surface": surface,
        "clients": len(rows),
        "total_mb": total / MB,
        "wall_s": last - first,
        "aggregate_mb_per_s": total / MB / (last - first),
        "per_client_mb_per_s": dist(r["mb_per_s"] for r in rows),
        "per_client_s": dist(r["seconds"] for r in rows),
        "before_first_chunk_s": dist(r.get("before_first_chunk_s") for r in rows),
        "after_last_chunk_s": dist(r.get("after_last_chunk_s") for r in rows),
        "workers_started": sum(r["worker_started"] for r in rows),
        "digests_ok": all(r["digest_ok"] for r in rows),
        "clients_detail": rows,
    }


def job_summary(released: float, rows: list[dict], workers: int) -> dict:
    by_start = sorted((r for r in rows if r["start_time"] > 0), key=lambda r: r["start_time"])
    ends = sorted(r["end_time"] for r in rows if r["end_time"] > 0)
    for r in rows:
        r["submit_s"] = r["t_ack"] - r["t_call"]
        r["submit_to_start_s"] = r["start_time"] - r["create_time"] if r["start_time"] > 0 else None
        stages = [e for e in r["events"] if e["type"] == "EVENT_STAGE"]
        r["first_stage_seen_s"] = stages[0]["arrived"] - r["t_ack"] if stages else None
        # the dispatcher writes the first STAGE event ("worker started"); the worker process writes the next one
        r["worker_boot_s"] = stages[1]["time"] - stages[0]["time"] if len(stages) > 1 else None
        r["first_worker_event_time"] = stages[1]["time"] if len(stages) > 1 else r["start_time"]
        r["run_s"] = r["end_time"] - r["start_time"] if r["start_time"] > 0 and r["end_time"] > 0 else None
        marks = stages + [e for e in r["events"] if e["type"] in ("EVENT_DONE", "EVENT_FAILED", "EVENT_CANCELLED")]
        r["stage_s"] = {}
        for i, (a, b) in enumerate(itertools.pairwise(marks)):  # a stage lasts until the next stage (or the end) event
            name = "worker boot" if i == 0 else (a["message"].split() or ["?"])[0]
            r["stage_s"][name] = r["stage_s"].get(name, 0.0) + b["time"] - a["time"]
        r["end_to_end_s"] = r["t_end_seen"] - r["t_call"]
        r["end_to_end_with_download_s"] = r["t_downloaded"] - r["t_call"]
        # watch delivery: server event time to arrival at the watcher (events written after the watch began)
        r["delivery_s"] = [e["arrived"] - e["time"] for e in r["events"] if e["time"] >= r["watch_started"]]
    gaps = []
    for r in by_start:
        freed = [e for e in ends if e <= r["start_time"]]
        ready = max(r["create_time"], freed[-1]) if freed else r["create_time"]
        r["dispatch_gap_s"] = r["start_time"] - ready
        # "queue-free": the job was waiting when a slot freed (it was acknowledged before that job ended)
        if freed and r["create_time"] < freed[-1]:
            gaps.append(r["dispatch_gap_s"])
    first_call = min(r["t_call"] for r in rows)
    makespan = max(r["t_end_seen"] for r in rows) - first_call
    runs = [r["run_s"] for r in rows if r["run_s"] is not None]
    return {
        "clients": len(rows),
        "workers": workers,
        "states": {s: sum(r["state"] == s for r in rows) for s in sorted({r["state"] for r in rows})},
        "cached": sum(r["cached"] for r in rows),
        "sha256_ok": sum(r["sha256_ok"] for r in rows),
        "retries": sum(max(0, r["attempts"] - 1) for r in rows),
        "makespan_s": makespan,
        "jobs_per_minute": len(rows) / makespan * 60,
        "ideal_makespan_s": sum(runs) / workers if runs else None,
        "slot_utilisation": (sum(runs) / workers / makespan) if runs else None,
        "submit_s": dist(r["submit_s"] for r in rows),
        "submit_to_start_s": dist(r["submit_to_start_s"] for r in rows),
        "first_stage_seen_s": dist(r["first_stage_seen_s"] for r in rows),
        "dispatch_gap_s": dist(gaps),
        "dispatch_gap_all_s": dist(r.get("dispatch_gap_s") for r in rows),
        "worker_boot_s": dist(r["worker_boot_s"] for r in rows),
        "run_s": dist(runs),
        "stage_mean_s": {
            name: float(np.mean([r["stage_s"].get(name, 0.0) for r in rows]))
            for name in dict.fromkeys(n for r in rows for n in r["stage_s"])
        },
        "end_to_end_s": dist(r["end_to_end_s"] for r in rows),
        "end_to_end_with_download_s": dist(r["end_to_end_with_download_s"] for r in rows),
        "event_delivery_s": dist(d for r in rows for d in r["delivery_s"]),
        "jobs": rows,
    }


def histogram_delta(before: dict, after: dict, name: str) -> dict:
    """One histogram's samples over phase 2 only (after minus before), with the bucket counts."""
    out: dict[str, Any] = {}
    for key, value in after.items():
        if key.startswith(name):
            out[key] = value - before.get(key, 0.0)
    count = out.get(f"{name}_count", 0.0)
    return {
        "count": count,
        "sum": out.get(f"{name}_sum", 0.0),
        "mean": out.get(f"{name}_sum", 0.0) / count if count else None,
        "buckets": {k.split("le=")[1].rstrip("}"): v for k, v in out.items() if "_bucket" in k},
    }


# -- output ------------------------------------------------------------------------------------------------------------
def plot_timeline(
    jobs: list[dict],
    released: float,
    path: Path,
    workers: int,
    title: str | None = None,
    label=lambda r: f"client {r['index']}",
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    order = sorted(jobs, key=lambda r: (r["create_time"], r["index"]))
    fig, ax = plt.subplots(figsize=(10, 0.32 * len(order) + 1.6))
    for y, r in enumerate(order):
        c, s, w, e = (
            r["create_time"] - released,
            r["start_time"] - released,
            r["first_worker_event_time"] - released,
            r["end_time"] - released,
        )
        ax.barh(y, r["t_ack"] - r["t_call"], left=r["t_call"] - released, color="#d62728", height=0.6)
        ax.barh(y, s - c, left=c, color="#c7c7c7", height=0.6)
        ax.barh(y, w - s, left=s, color="#ff7f0e", height=0.6)
        ax.barh(y, e - w, left=w, color="#1f77b4", height=0.6)
        ax.plot([r["t_end_seen"] - released], [y], "k|", markersize=8)
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    ax.set_yticks(range(len(order)), [label(r) for r in order], fontsize=7)
    ax.invert_yaxis()
    ax.set_xlim(left=0)
    ax.set_xlabel("seconds since the clients were released")
    ax.set_title(
        title
        or f"{len(order)} concurrent clients, {workers} worker slot{'s' if workers > 1 else ''}, "
        "jobs in submission order",
        fontsize=10,
        pad=24,
    )
    ax.legend(
        handles=[
            Patch(color="#d62728", label="submit call"),
            Patch(color="#c7c7c7", label="queued"),
            Patch(color="#ff7f0e", label="worker boot"),
            Patch(color="#1f77b4", label="running"),
            Line2D([], [], color="k", marker="|", linestyle="", label="DONE seen by the watcher"),
        ],
        loc="lower center",
        bbox_to_anchor=(0.5, 1.06),
        ncol=5,
        fontsize=8,
        frameon=False,
    )
    ax.grid(axis="x", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def print_tables(uploads: list[dict], jobs: dict, hist: dict, header: str) -> None:
    from rich import box
    from rich.console import Console
    from rich.table import Table

    console = Console(width=170)
    console.print(header)
    t = Table(
        "surface",
        "clients",
        "MB each",
        "aggregate MB/s",
        "per-client MB/s p50 (min-max)",
        "call s p50 / max",
        "pre-send s p50",
        "tail s p50",
        "wall s",
        box=box.MARKDOWN,
        title="Phase 1: concurrent uploads over loopback, median round (pre-send: call to first chunk "
        "taken, the client's sha256 pass; tail: last chunk taken to acknowledgement)",
    )
    for u in uploads:
        pc, ps, a, b = u["per_client_mb_per_s"], u["per_client_s"], u["before_first_chunk_s"], u["after_last_chunk_s"]
        t.add_row(
            u["surface"].split()[0],
            str(u["clients"]),
            f"{u['total_mb'] / u['clients']:.1f}",
            f"{u['aggregate_mb_per_s']:.1f}",
            f"{pc['p50']:.1f} ({pc['min']:.1f}-{pc['max']:.1f})",
            f"{ps['p50']:.2f} / {ps['max']:.2f}",
            f"{a['p50']:.2f}" if a.get("n") else "-",
            f"{b['p50']:.2f}" if b.get("n") else "-",
            f"{u['wall_s']:.2f}",
        )
    t.caption = "aggregate MB/s of every round: " + "; ".join(
        f"{u['surface'].split()[0]} " + ", ".join(f"{x:.0f}" for x in u["aggregate_mb_per_s_each_round"])
        for u in uploads
    )
    if uploads:
        console.print(t)
    t = Table(
        "measure",
        "p50",
        "p90",
        "max",
        "mean",
        box=box.MARKDOWN,
        title=f"Phase 2: {jobs['clients']} jobs (tiny), {jobs['workers']} worker slot(s)",
    )
    rows = [
        ("submit call (upload + ack)", "submit_s", 1e3, "ms"),
        ("submit-to-start (server: start - create)", "submit_to_start_s", 1, "s"),
        ("submit-to-start (watcher: first STAGE seen - ack)", "first_stage_seen_s", 1, "s"),
        ("dispatch gap, queued jobs (start - previous end)", "dispatch_gap_s", 1e3, "ms"),
        ("worker boot (start event - worker's first event)", "worker_boot_s", 1, "s"),
        ("run (start - end)", "run_s", 1, "s"),
        ("end to end (submit call - DONE seen)", "end_to_end_s", 1, "s"),
        ("end to end + download", "end_to_end_with_download_s", 1, "s"),
        ("event delivery (event time - arrival at watcher)", "event_delivery_s", 1e3, "ms"),
    ]
    for label, key, scale, unit in rows:
        d = jobs[key]
        if not d.get("n"):
            t.add_row(label, "-", "-", "-", "-")
            continue
        digits = 1 if unit == "ms" else 2
        cells = [f"{d[k] * scale:.{digits}f} {unit}" for k in ("p50", "p90", "max", "mean")]
        t.add_row(f"{label} [n={d['n']}]", *cells)
    console.print(t)
    console.print(
        "mean seconds per stage of a run: "
        + ", ".join(f"{name} {sec:.2f}" for name, sec in jobs["stage_mean_s"].items())
    )
    mean = f"{hist['mean']:.3f} s" if hist.get("mean") is not None else "-"
    console.print(
        f"jobs/minute {jobs['jobs_per_minute']:.2f} (makespan {jobs['makespan_s']:.1f} s; sum of runs / "
        f"slots {jobs['ideal_makespan_s']:.1f} s, slot utilisation {jobs['slot_utilisation']:.0%}); "
        f"states {jobs['states']}, cached {jobs['cached']}, retries {jobs['retries']}, "
        f"bundles sha256 ok {jobs['sha256_ok']}/{jobs['clients']}; "
        f"server nbvh_submit_to_start_seconds: count {hist['count']:.0f}, mean {mean}"
    )


def source_state() -> dict[str, Any]:
    """The commit measured, and the service files that differ from it (a bench run on a tree being edited)."""

    def git(*cmd: str) -> str:
        try:
            return subprocess.run(["git", *cmd], cwd=REPO, capture_output=True, text=True, timeout=30).stdout.rstrip(
                "\n"
            )
        except (OSError, subprocess.SubprocessError):
            return ""

    dirty = git("status", "--porcelain", "--", "server", "client/api", "proto", "worker/jobs")
    return {"commit": git("rev-parse", "HEAD"), "uncommitted_service_files": [line[3:] for line in dirty.splitlines()]}


# -- distributed mode ------------------------------------------------------------------------------------------------
def read_stream(redis_url: str, job_ids: set[str]) -> dict[str, list[dict]]:
    """The workers' own events for these jobs from the ``nbvh:events`` stream, in stream order, worker clock."""
    import redis

    from nbvh.proto import worker as wire

    client = redis.Redis.from_url(redis_url)
    out: dict[str, list[dict]] = {j: [] for j in job_ids}
    try:
        for entry_id, fields in client.xrange(wire.EVENTS_STREAM):
            if fields.get(b"job_id", b"").decode() not in out:
                continue
            event = wire.event_from_entry(fields)
            kind = wire.kind(event)
            out[event.job_id].append(
                {
                    "id": entry_id.decode(),
                    "run_id": event.run_id,
                    "worker": event.worker,
                    "type": kind,
                    "time": event.time.ToNanoseconds() / 1e9,
                    "message": event.stage.message if kind == "stage" else "",
                    "step": event.progress.step if kind == "progress" else None,
                }
            )
    finally:
        client.close()
    return out


def _worker_key(e: dict):
    return {
        "started": ("started",),
        "stage": ("stage", e["message"]),
        "progress": ("progress", e["step"]),
        "done": ("done",),
    }.get(e["type"])


def _watcher_key(e: dict):
    if e["type"] == "EVENT_STAGE":
        return ("started",) if e["message"].startswith("worker started") else ("stage", e["message"])
    return {"EVENT_PROGRESS": ("progress", e["step"]), "EVENT_DONE": ("done",)}.get(e["type"])


def worker_side(rows: list[dict], stream: dict[str, list[dict]]) -> None:
    """Adds to each job what its worker says: which worker ran it, the worker-clock start / first stage / done, and
    each worker event matched to the event the watcher received for it (worker -> replica -> watcher)."""
    for r in rows:
        entries = stream.get(r["job"], [])
        r["runs_started"] = len({e["run_id"] for e in entries if e["type"] == "started"})
        mine = [e for e in entries if e["run_id"] == r["run_id"]]
        started = next((e for e in mine if e["type"] == "started"), None)
        done = next((e for e in mine if e["type"] == "done"), None)
        stages = [e for e in mine if e["type"] == "stage"]
        r["worker"] = started["worker"] if started else None
        r["w_started"] = started["time"] if started else None
        r["w_done"] = done["time"] if done else None
        r["worker_boot_worker_clock_s"] = stages[0]["time"] - started["time"] if started and stages else None
        pending: dict[tuple, list[int]] = {}
        for i, e in enumerate(mine):
            if (k := _worker_key(e)) is not None:
                pending.setdefault(k, []).append(i)
        matched = []  # (index in the worker's order, watcher event), in the watcher's order
        for c in r["events"]:
            k = _watcher_key(c)
            if k is not None and pending.get(k):
                matched.append((pending[k].pop(0), c))
        r["worker_events"] = sum(_worker_key(e) is not None for e in mine)
        r["worker_events_not_seen"] = sum(len(v) for v in pending.values())
        r["worker_events_reordered"] = sum(b < a for (a, _), (b, _) in itertools.pairwise(matched))
        r["worker_to_watcher_s"] = [
            c["arrived"] - mine[i]["time"] for i, c in matched if mine[i]["time"] >= r["watch_started"]
        ]
        r["worker_to_apply_s"] = [c["time"] - mine[i]["time"] for i, c in matched]


def slot_gaps(rows: list[dict], start: str, end: str) -> list[float]:
    """Dispatch gap on each worker: a job's start minus the end of the job before it on the same worker, for jobs
    that were already acknowledged (waiting) when that job ended."""
    by_worker: dict[str, list[dict]] = {}
    for r in rows:
        if r.get("worker") is not None and r.get(start) and r.get(end):
            by_worker.setdefault(r["worker"], []).append(r)
    gaps = []
    for jobs in by_worker.values():
        jobs.sort(key=lambda r: r[start])
        gaps += [b[start] - a[end] for a, b in itertools.pairwise(jobs) if b["create_time"] < a[end]]
    return gaps


def run_summary(
    mode: str,
    workers: int,
    released: float,
    rows: list[dict],
    hist: dict,
    stream: dict | None = None,
    ready_s: list[float] | None = None,
) -> dict:
    s = job_summary(released, rows, workers)
    if stream is None:  # embedded, one slot: every job on it
        assert workers == 1
        for r in rows:
            r["worker"] = "slot"
    else:
        worker_side(rows, stream)
    s.update(
        mode=mode,
        released=released,
        server_submit_to_start_histogram=hist,
        dispatch_gap_slot_s=dist(slot_gaps(rows, "start_time", "end_time")),
        jobs_per_replica={t: sum(r["target"] == t for r in rows) for t in sorted({r["target"] for r in rows})},
    )
    if stream is not None:
        s.update(
            dispatch_gap_worker_clock_s=dist(slot_gaps(rows, "w_started", "w_done")),
            worker_boot_worker_clock_s=dist(r["worker_boot_worker_clock_s"] for r in rows),
            event_delivery_from_worker_s=dist(d for r in rows for d in r["worker_to_watcher_s"]),
            event_apply_lag_s=dist(d for r in rows for d in r["worker_to_apply_s"]),
            jobs_per_worker={w: sum(r["worker"] == w for r in rows) for w in sorted({str(r["worker"]) for r in rows})},
            runs_started=sum(r["runs_started"] for r in rows),
            worker_events=sum(r["worker_events"] for r in rows),
            worker_events_not_seen=sum(r["worker_events_not_seen"] for r in rows),
            worker_events_reordered=sum(r["worker_events_reordered"] for r in rows),
            worker_process_ready_s=ready_s,
        )
    # The table's row, start minus the previous end on the same worker: the embedded dispatcher stamps both in the
    # server; a distributed worker stamps its own "done" and next "started" (the records' end_time is later: a
    # replica stamps it after adopting the results from S3, by when the worker may well have started the next job).
    if stream is not None:
        s["dispatch_gap_server_record_s"] = s["dispatch_gap_slot_s"]
        s["dispatch_gap_s"] = s["dispatch_gap_worker_clock_s"]
    else:
        s["dispatch_gap_s"] = s["dispatch_gap_slot_s"]
    return s


def run_problems(run: dict) -> list[str]:
    rows, n, name = run["jobs"], run["clients"], run["name"]
    out = []
    if run["states"].get("SUCCEEDED", 0) != n:
        out.append(
            f"{name}: job states {run['states']}: "
            + "; ".join(f"client {r['index']}: {r['state']} {r['error']}" for r in rows if r["state"] != "SUCCEEDED")
        )
    if run["sha256_ok"] != n:
        out.append(f"{name}: only {run['sha256_ok']}/{n} downloaded bundles match their sha256")
    if run["cached"]:
        out.append(f"{name}: {run['cached']} jobs were served from the cache (assets not distinct?)")
    if run.get("runs_started", n) != n:
        out.append(f"{name}: {run['runs_started']} worker runs started for {n} jobs (a job ran more than once)")
    return out


def print_comparison(runs: list[dict], header: str) -> None:
    from rich import box
    from rich.console import Console
    from rich.table import Table

    console = Console(width=200)
    console.print(header)
    t = Table(
        "measure (p50 / p90 / max)",
        *[r["name"] for r in runs],
        box=box.MARKDOWN,
        title=f"Phase 2, {runs[0]['clients']} tiny jobs from concurrent clients: embedded server vs distributed",
    )

    def d3(key: str, ms: bool = False):
        def cell(run: dict) -> str:
            d = run.get(key)
            if not d or not d.get("n"):
                return "-"
            f = (lambda x: f"{x * 1e3:.0f}") if ms else (lambda x: f"{x:.2f}")
            return f"{f(d['p50'])} / {f(d['p90'])} / {f(d['max'])}" + (" ms" if ms else " s") + f" [n={d['n']}]"

        return cell

    base = runs[0]["jobs_per_minute"]
    rows = [
        ("jobs / minute", lambda r: f"{r['jobs_per_minute']:.2f}"),
        (f"  ratio to {runs[0]['name']}", lambda r: f"{r['jobs_per_minute'] / base:.2f}x"),
        ("makespan (first submit call - last DONE seen)", lambda r: f"{r['makespan_s']:.1f} s"),
        ("worker utilisation (sum of runs / workers / makespan)", lambda r: f"{r['slot_utilisation']:.0%}"),
        ("submit call (upload + ack)", d3("submit_s", ms=True)),
        ("submit-to-start (server: start - create)", d3("submit_to_start_s")),
        ("submit-to-start (watcher: first STAGE seen - ack)", d3("first_stage_seen_s")),
        ("dispatch gap, queued jobs (start - prev. end, same worker)", d3("dispatch_gap_s", ms=True)),
        ("  distributed: job records (start_time - prev. end_time)", d3("dispatch_gap_server_record_s", ms=True)),
        ("worker boot (start event - job process's first event)", d3("worker_boot_s")),
        ("  same, worker clock (incl. asset download from S3)", d3("worker_boot_worker_clock_s")),
        ("run (start - end, server)", d3("run_s")),
        ("end to end + download", d3("end_to_end_with_download_s")),
        ("event delivery (server event time - watcher arrival)", d3("event_delivery_s", ms=True)),
        ("  worker -> watcher (worker clock - arrival)", d3("event_delivery_from_worker_s", ms=True)),
        ("  worker -> applied by a replica", d3("event_apply_lag_s", ms=True)),
        (
            "worker process start (spawn - Celery ready)",
            lambda r: (
                ", ".join(f"{x:.1f}" for x in r["worker_process_ready_s"]) + " s"
                if r.get("worker_process_ready_s")
                else "-"
            ),
        ),
        (
            "jobs per worker",
            lambda r: (
                ", ".join(f"{k} {v}" for k, v in r["jobs_per_worker"].items()) if r.get("jobs_per_worker") else "-"
            ),
        ),
        ("states / sha256 ok / retries", lambda r: f"{r['states']} / {r['sha256_ok']}/{r['clients']} / {r['retries']}"),
        (
            "worker events not seen by the watcher / reordered",
            lambda r: (
                f"{r['worker_events_not_seen']} / {r['worker_events_reordered']} of {r['worker_events']}"
                if "worker_events" in r
                else "-"
            ),
        ),
        ("load average (1 min) before -> after", lambda r: f"{r['load_before'][0]:.1f} -> {r['load_after'][0]:.1f}"),
        ("CPU s per job: all of this bench", lambda r: f"{r['cpu_s_per_job']['bench']:.2f}"),
        (
            "  nbvh-server (embedded: incl. job processes)",
            lambda r: "{:.2f}".format(
                r["cpu_s_per_job"].get("server (incl. job processes)", r["cpu_s_per_job"].get("server replicas", 0))
            ),
        ),
        (
            "  workers incl. job processes",
            lambda r: (
                f"{r['cpu_s_per_job']['workers (incl. job processes)']:.2f}"
                if "workers (incl. job processes)" in r["cpu_s_per_job"]
                else "-"
            ),
        ),
        (
            "  postgres + redis + minio",
            lambda r: (
                "{:.2f}".format(sum(r["cpu_s_per_job"].get(k, 0.0) for k in ("postgres", "redis", "minio")))
                if "postgres" in r["cpu_s_per_job"]
                else "-"
            ),
        ),
        (
            f"  clients ({runs[0]['clients']} processes) + bench",
            lambda r: f"{r['cpu_s_per_job']['clients and bench']:.2f}",
        ),
        (
            f"other sessions' share of the {os.cpu_count()} CPUs during the run",
            lambda r: f"{r['other_processes_cpu_share']:.0%}",
        ),
    ]
    for label, cell in rows:
        t.add_row(label, *[cell(r) for r in runs])
    console.print(t)
    for r in runs:
        console.print(
            f"{r['name']}: mean seconds per stage: "
            + ", ".join(f"{name} {sec:.2f}" for name, sec in r["stage_mean_s"].items())
        )


def phase2(targets: list[str], assets: list[Path], steps: int, out_dir: Path, timeout: float, cpu_parts):
    """Every client process submits its asset to ``targets[i % len(targets)]`` (submissions alternate between the
    replicas), watches and downloads through that same replica. Returns (release time, rows, CPU seconds from the
    release to the last client's end, by part: ``cpu_parts()`` names the pids)."""
    from cluster import cpu_delta, cpu_snapshot

    out_dir.mkdir(parents=True, exist_ok=True)
    before: dict[str, float] = {}
    (released,), rows = run_clients(
        "job",
        [
            dict(target=targets[i % len(targets)], asset=str(p), steps=steps, out_dir=str(out_dir))
            for i, p in enumerate(assets)
        ],
        timeout,
        on_release=lambda: before.update(cpu_snapshot(cpu_parts())),
    )
    return released, rows, cpu_delta(before, cpu_snapshot(cpu_parts()))


def main_distributed(args: argparse.Namespace) -> int:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from cluster import Cluster, exit_on_sigterm

    exit_on_sigterm()  # SIGTERM / SIGHUP unwind like Ctrl-C: every process and folder below is cleaned up
    workers_list = [int(x) for x in args.workers_list.split(",") if x.strip()]
    out = args.out or RESULTS / "service_distributed.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    if args.keep:
        shutil.rmtree(args.keep, ignore_errors=True)
        args.keep.mkdir(parents=True)
        folder = args.keep
    else:
        folder = Path(tempfile.mkdtemp(prefix="nbvh-bench-distributed-"))
    preview = [] if args.preview else ["--no-preview"]
    load_before, t_begin = os.getloadavg(), time.time()
    runs: list[dict] = []
    embedded: ServerProcess | None = None
    startup: dict[str, float] = {}

    def measured(
        name: str,
        mode: str,
        workers: int,
        released: float,
        rows: list[dict],
        hist: dict,
        load: tuple,
        cpu: dict,
        **extra,
    ) -> None:
        run = run_summary(mode, workers, released, rows, hist, **extra)
        window = max(r["t_downloaded"] for r in rows) - released
        run.update(
            name=name,
            replicas=len({r["target"] for r in rows}),
            load_before=load,
            load_after=os.getloadavg(),
            cpu_s=cpu,
            cpu_window_s=window,
            cpu_s_per_job={k: v / len(rows) for k, v in cpu.items()},
            other_processes_cpu_share=cpu["other processes"] / ((os.cpu_count() or 1) * window),
        )
        png = out.with_name(f"{out.stem}_timeline_{name.replace(' ', '_').replace(',', '')}.png")
        worker = (
            (lambda r: f"client {r['index']} · {r['worker']}")
            if mode == "distributed"
            else (lambda r: f"client {r['index']}")
        )
        plot_timeline(
            rows,
            released,
            png,
            workers,
            label=worker,
            title=(f"{name}: {len(rows)} tiny jobs from concurrent clients, in submission order"),
        )
        run["timeline_png"] = str(png)
        runs.append(run)
        print(
            f"{name}: {run['jobs_per_minute']:.2f} jobs/minute, makespan {run['makespan_s']:.1f} s, states "
            f"{run['states']}",
            file=sys.stderr,
            flush=True,
        )

    try:
        t = time.perf_counter()
        assets = []
        for i in range(args.clients):  # the same assets in every configuration (each has a store of its own)
            p = folder / "assets" / f"parts{i:02d}.glb"
            p.parent.mkdir(parents=True, exist_ok=True)
            write_test_glb(p, seed=i)
            assets.append(p)
        print(f"assets generated in {time.perf_counter() - t:.1f} s", file=sys.stderr, flush=True)

        def run_embedded() -> None:
            nonlocal embedded
            load = os.getloadavg()
            embedded = ServerProcess(
                folder / "embedded",
                "--workers",
                "1",
                "--worker-threads",
                "1",
                "--max-active-jobs-per-tenant",
                "100000",
                *preview,
                label="embedded server",
            )
            embedded.start(timeout=120, ready=True)
            print(f"embedded server up ({embedded.target}), 1 worker slot", file=sys.stderr, flush=True)
            server_pid = embedded.proc.pid
            released, rows, cpu = phase2(
                [embedded.target],
                assets,
                args.steps,
                folder / "bundles" / "embedded",
                args.timeout,
                lambda: {"server (incl. job processes)": [server_pid]},
            )
            hist = histogram_delta({}, embedded.metrics(), "nbvh_submit_to_start_seconds")
            embedded.stop()
            embedded = None
            measured("embedded, 1 slot", "embedded", 1, released, rows, hist, load, cpu)

        if not args.no_embedded and not args.embedded_last:
            run_embedded()
        t = time.perf_counter()
        with Cluster(folder / "cluster", heartbeat_timeout_s=args.heartbeat_timeout, preview=args.preview) as cluster:
            try:
                print(f"Redis, MinIO, PostgreSQL up in {time.perf_counter() - t:.1f} s", file=sys.stderr, flush=True)
                for n in workers_list:
                    assert cluster.postgres is not None and cluster.redis is not None
                    load = os.getloadavg()
                    database = cluster.postgres.create_database(f"nbvh_bench_{n}w")
                    servers = cluster.start_servers(args.replicas, database, prefix=f"run-{n}w")
                    ready = cluster.start_workers(n)
                    startup[f"{n}w servers"] = cluster.startup_s["servers"]
                    print(
                        f"{args.replicas} server replica(s) ({', '.join(s.target for s in servers)}) and {n} "
                        f"worker(s) up",
                        file=sys.stderr,
                        flush=True,
                    )
                    released, rows, cpu = phase2(
                        [s.target for s in servers],
                        assets,
                        args.steps,
                        folder / "bundles" / f"{n}w",
                        args.timeout,
                        cluster.cpu_parts,
                    )
                    cluster.check_alive()
                    stream = read_stream(cluster.redis.url, {r["job"] for r in rows})
                    total: dict[str, float] = {}
                    for s in servers:
                        for k, v in s.metrics().items():
                            total[k] = total.get(k, 0.0) + v
                    hist = histogram_delta({}, total, "nbvh_submit_to_start_seconds")
                    cluster.stop_workers()
                    cluster.stop_servers()
                    measured(
                        f"distributed, {n} worker{'s' if n > 1 else ''}",
                        "distributed",
                        n,
                        released,
                        rows,
                        hist,
                        load,
                        cpu,
                        stream=stream,
                        ready_s=ready,
                    )
                startup.update({k: v for k, v in cluster.startup_s.items() if k != "servers"})
            except Exception:
                print(f"cluster logs:\n{cluster.logs()}", file=sys.stderr)
                raise
        if not args.no_embedded and args.embedded_last:
            run_embedded()
        runs.sort(key=lambda r: r["mode"] != "embedded")  # the embedded run is the table's first column
    except MissingBinary as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except (KeyboardInterrupt, SystemExit) as exc:  # Ctrl-C, SIGTERM, SIGHUP: the cluster is stopped by now
        print(f"interrupted ({type(exc).__name__}); stopping what is left and removing {folder}", file=sys.stderr)
        return 130 if isinstance(exc, KeyboardInterrupt) else int(exc.code or 1)
    except Exception as exc:
        import traceback

        traceback.print_exc()
        print(f"error: {exc}", file=sys.stderr)
        if embedded is not None:
            print(f"embedded server log tail:\n{embedded.log_tail()}", file=sys.stderr)
        return 2
    finally:
        if embedded is not None:
            embedded.stop()
        if not args.keep:
            shutil.rmtree(folder, ignore_errors=True)

    load_after = os.getloadavg()
    header = (
        f"{args.clients} clients (one process each) per configuration, tiny preset, {args.steps} steps, preview "
        f"{'on' if args.preview else 'off'}; embedded: nbvh-server --workers 1 --worker-threads 1 (SQLite, "
        f"local blobs); distributed: {args.replicas} nbvh-server replica(s) (submissions alternate) + PostgreSQL"
        f" + MinIO + Redis, N x nbvh-worker serve --threads 1; {os.cpu_count()} CPUs shared with other "
        f"sessions, loopback; 1-minute load average {load_before[0]:.1f} before, {load_after[0]:.1f} after; "
        f"wall {time.time() - t_begin:.0f} s"
    )
    print_comparison(runs, header)
    by_name = {r["name"]: r for r in runs}
    ratios = {f"{r['name']} / {runs[0]['name']}": r["jobs_per_minute"] / runs[0]["jobs_per_minute"] for r in runs[1:]}
    dist_runs = [r for r in runs if r["mode"] == "distributed"]
    for a, b in itertools.pairwise(dist_runs):
        ratios[f"{b['name']} / {a['name']}"] = b["jobs_per_minute"] / a["jobs_per_minute"]
    print("jobs/minute ratios: " + "; ".join(f"{k} {v:.2f}x" for k, v in ratios.items()))
    out.write_text(
        json.dumps(
            {
                "machine": platform.processor() or platform.machine(),
                "cpus": os.cpu_count(),
                "load_average_before": load_before,
                "load_average_after": load_after,
                "wall_s": time.time() - t_begin,
                "source": source_state(),
                "config": {
                    "clients": args.clients,
                    "steps": args.steps,
                    "preset": "tiny",
                    "preview": args.preview,
                    "replicas": args.replicas,
                    "workers_list": workers_list,
                    "worker_threads": 1,
                    "embedded": not args.no_embedded,
                    "embedded_last": args.embedded_last,
                    "heartbeat_timeout_s": args.heartbeat_timeout,
                },
                "startup_s": startup,
                "jobs_per_minute_ratios": ratios,
                "runs": list(by_name.values()),
            },
            indent=2,
        )
    )
    print(f"wrote {out} and " + ", ".join(r["timeline_png"] for r in runs), file=sys.stderr)
    problems = [p for r in runs for p in run_problems(r)]
    for p in problems:
        print(f"FAIL: {p}", file=sys.stderr)
    return 1 if problems else 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--clients", type=int, default=20, help="concurrent clients (processes)")
    parser.add_argument("--workers", type=int, default=1, help="server worker slots (jobs trained at once)")
    parser.add_argument("--upload-mb", type=float, default=20.0, help="phase-1 asset size per client, MB (0: skip)")
    parser.add_argument("--steps", type=int, default=40, help="training steps of the phase-2 jobs (preset tiny)")
    parser.add_argument(
        "--rounds",
        type=int,
        default=3,
        help="phase-1 rounds per surface, gRPC and REST alternating; the median round is reported",
    )
    parser.add_argument("--no-rest", action="store_true", help="phase 1 over gRPC only")
    parser.add_argument("--timeout", type=float, default=1800, help="seconds a phase may take before it fails")
    parser.add_argument("--keep", type=Path, help="keep assets, bundles and the server's data in this folder")
    parser.add_argument(
        "--runners",
        default="warm",
        help="comma-separated phase-2 runs by how the server starts job processes: warm (forked "
        "from its fork server) or fresh (a run-job interpreter each); e.g. fresh,warm",
    )
    parser.add_argument(
        "--out",
        type=Path,
        help="results JSON (default bench/results/service.json, service_distributed.json with --distributed)",
    )
    g = parser.add_argument_group("distributed mode")
    g.add_argument(
        "--distributed",
        action="store_true",
        help="phase 2 only, on an embedded 1-slot server and on a distributed cluster per --workers-list",
    )
    g.add_argument("--workers-list", default="1,2", help="worker processes of each distributed run")
    g.add_argument("--replicas", type=int, default=2, help="nbvh-server replicas; submissions alternate")
    g.add_argument("--no-embedded", action="store_true", help="skip the embedded 1-slot comparison run")
    g.add_argument(
        "--embedded-last",
        action="store_true",
        help="run the embedded comparison after the distributed runs (default: first), to see order effects",
    )
    g.add_argument(
        "--no-preview", dest="preview", action="store_false", help="jobs render no preview image (all configurations)"
    )
    g.add_argument(
        "--heartbeat-timeout",
        type=float,
        help="NBVH_SERVER_HEARTBEAT_TIMEOUT_S of the replicas (default: the server's)",
    )
    args = parser.parse_args()
    if args.distributed:
        return main_distributed(args)
    args.out = args.out or RESULTS / "service.json"
    runners = [r.strip() for r in args.runners.split(",") if r.strip()]
    unknown = sorted(set(runners) - set(RUNNER_FLAGS))
    if unknown or not runners:
        parser.error(f"--runners: {', '.join(unknown) or 'none given'}; use {', '.join(RUNNER_FLAGS)}")
    if args.keep:
        shutil.rmtree(args.keep, ignore_errors=True)
        args.keep.mkdir(parents=True)
        folder = args.keep
    else:
        folder = Path(tempfile.mkdtemp(prefix="nbvh-bench-service-"))
    (folder / "assets").mkdir(exist_ok=True)
    (folder / "bundles").mkdir(exist_ok=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    server: ServerProcess | None = None
    load_before = os.getloadavg()
    try:
        t = time.perf_counter()
        big, big_sha = [], {}
        if args.upload_mb > 0:
            for i in range(args.clients):
                p = folder / "assets" / f"noise{i:02d}.glb"
                write_noise_glb(p, int(args.upload_mb * MB), seed=1000 + i)
                big.append(p)
                big_sha[i] = file_sha256(p)
        small = []
        for i in range(args.clients):
            p = folder / "assets" / f"parts{i:02d}.glb"
            write_test_glb(p, seed=i)
            small.append(p)
        print(f"assets generated in {time.perf_counter() - t:.1f} s", file=sys.stderr, flush=True)
        uploads = []
        if big:
            # phase 1 gets a server without worker slots: nothing is dispatched, so no worker process is spawned
            # (and killed) next to the uploads being measured; phase 2 gets a fresh one
            server = server_process(folder / "upload-server", workers=0).start(timeout=120)
            plan = ["grpc", "rest"] * args.rounds if not args.no_rest else ["grpc"] * args.rounds
            _, rows = run_clients(
                "upload",
                [dict(target=server.target, url=server.url, asset=str(p), steps=args.steps, plan=plan) for p in big],
                args.timeout,
                releases=len(plan),
            )
            steps = [r for client in rows for r in client["rounds"]]
            for surface, label in (("grpc", "gRPC (CreateJob stream)"), ("rest", "REST (raw-body POST)")):
                per_round = [[r for r in steps if r["step"] == i] for i, name in enumerate(plan) if name == surface]
                if per_round:
                    uploads.append(upload_summary(label, per_round, big_sha))
                    print(
                        f"{label}: aggregate MB/s per round "
                        + ", ".join(f"{x:.1f}" for x in uploads[-1]["aggregate_mb_per_s_each_round"]),
                        file=sys.stderr,
                        flush=True,
                    )

            server.stop()
        phase2, problems = [], []
        for n, runner in enumerate(runners):
            server = server_process(folder / f"job-server-{n}-{runner}", args.workers, runner).start(timeout=120)
            print(
                f"server up: gRPC {server.target}, REST {server.url}, {args.workers} worker slot(s), {runner} runner",
                file=sys.stderr,
                flush=True,
            )
            before = server.metrics()
            load_run = os.getloadavg()
            out_dir = folder / "bundles" / f"{n}-{runner}"
            out_dir.mkdir(parents=True)
            (released,), rows = run_clients(
                "job",
                [dict(target=server.target, asset=str(p), steps=args.steps, out_dir=str(out_dir)) for p in small],
                args.timeout,
            )
            after = server.metrics()
            server.stop()
            server = None
            jobs = job_summary(released, rows, args.workers)
            hist = histogram_delta(before, after, "nbvh_submit_to_start_seconds")
            suffix = "_timeline.png" if len(runners) == 1 else f"_timeline_{n}_{runner}.png"
            png = args.out.with_name(args.out.stem + suffix)
            plot_timeline(rows, released, png, args.workers)
            header = (
                f"{args.clients} clients (one process each), server with {args.workers} worker slot(s) x 1 "
                f"thread, {runner} runner, {os.cpu_count()} CPUs, loopback; phase-2 jobs: preset tiny, "
                f"{args.steps} steps; 1-minute load average {load_run[0]:.1f} before, {os.getloadavg()[0]:.1f} "
                "after (other processes included)"
            )
            print_tables(uploads if n == 0 else [], jobs, hist, header)
            phase2.append(
                {
                    "runner": runner,
                    "load_average_before": load_run,
                    "load_average_after": os.getloadavg(),
                    "jobs": jobs,
                    "server_submit_to_start_histogram": hist,
                    "server_metrics_after": after,
                    "timeline_png": str(png),
                }
            )
            label = f"{runner} runner (run {n + 1}): " if len(runners) > 1 else ""
            if jobs["states"].get("SUCCEEDED", 0) != args.clients:
                problems.append(
                    f"{label}job states {jobs['states']}: "
                    + "; ".join(
                        f"client {r['index']}: {r['state']} {r['error']}" for r in rows if r["state"] != "SUCCEEDED"
                    )
                )
            if jobs["sha256_ok"] != args.clients:
                problems.append(f"{label}only {jobs['sha256_ok']}/{args.clients} downloaded bundles match their sha256")
            if jobs["cached"]:
                problems.append(
                    f"{label}{jobs['cached']} phase-2 jobs were served from the cache (assets not distinct?)"
                )
        if len(phase2) > 1:
            first = phase2[0]
            print(
                "jobs/minute: "
                + "; ".join(f"{r['runner']} {r['jobs']['jobs_per_minute']:.2f}" for r in phase2)
                + "; ratios to the first: "
                + "; ".join(
                    f"{r['runner']} / {first['runner']} "
                    f"{r['jobs']['jobs_per_minute'] / first['jobs']['jobs_per_minute']:.2f}x"
                    for r in phase2[1:]
                )
            )
        result = {
            "machine": platform.processor() or platform.machine(),
            "cpus": os.cpu_count(),
            "load_average_before": load_before,
            "load_average_after": os.getloadavg(),
            "source": source_state(),
            "config": {
                "clients": args.clients,
                "workers": args.workers,
                "worker_threads": 1,
                "upload_mb": args.upload_mb,
                "steps": args.steps,
                "preset": "tiny",
                "runners": runners,
            },
            "uploads": uploads,
        }
        if len(phase2) == 1:  # the layout of a one-runner run, as before --runners existed
            result.update(
                {k: v for k, v in phase2[0].items() if k not in ("load_average_before", "load_average_after")}
            )
        else:
            result["phase2"] = phase2
        args.out.write_text(json.dumps(result, indent=2))
        print(f"wrote {args.out} and " + ", ".join(r["timeline_png"] for r in phase2), file=sys.stderr)
        for u in uploads:
            if not u["digests_ok"]:
                problems.append(f"{u['surface']}: the server's asset sha256 differs from the uploaded file's")
        for p in problems:
            print(f"FAIL: {p}", file=sys.stderr)
        return 1 if problems else 0
    except Exception as exc:
        print(f"error: {exc}", file=sys.stderr)
        if server is not None:
            print(f"server log tail:\n{server.log_tail()}", file=sys.stderr)
        return 2
    finally:
        if server is not None:
            server.stop()
        if not args.keep:
            shutil.rmtree(folder, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
