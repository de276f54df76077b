"""Load on one embedded replica: many concurrent watchers of one job, and one very large streamed upload.

    nice python bench/load.py                                  # 500 watchers for 25 s, then a 2 GB upload per surface
    nice python bench/load.py --watchers 100 --upload-gb 0     # watchers only
    nice python bench/load.py --watchers 0 --upload-gb 0.5 --surfaces rest

Phase 1, watchers: one ``nbvh-server serve`` process (embedded mode, one worker slot, ``tests.support.service``'s
``ServerProcess``) trains one tiny job with far more steps than it will get to (so it emits progress events, at most
two a second, for as long as wanted). ``--watchers`` watchers attach to it, half over SSE (``GET
/v1/jobs/{id}/events``, httpx async streaming) and half over gRPC ``WatchJob`` (grpc.aio, one channel and so one
TCP connection each, as N machines would have), spread over ``--client-procs`` client processes per transport
(each an asyncio loop). Once every watcher has its first (replayed) event, the clock runs ``--duration`` seconds
and the job is cancelled; every watcher then ends on the CANCELLED event. Each event carries the server's
timestamp (``JobEvent.time``, stamped when the server recorded the event); one machine, one clock, so delivery
latency is the watcher's arrival time minus that. Only events recorded after every watcher had connected count
for latency (earlier ones are a replay). Each watcher's sequence numbers are checked against the job's full event
list (read once after the job ended): any lost, duplicated or out-of-order event is listed.

Phase 2, upload: a second server with no worker slots (``--workers 0``, so no job process runs beside the upload)
and ``--max-upload-bytes`` raised above the upload (the default limit, ``max_upload_bytes`` /
``NBVH_SERVER_MAX_UPLOAD_BYTES``, is 2 GiB). The client sends ``--upload-gb`` GB of OBJ text (the same 1 MiB
block of vertex lines again and again, made by a generator: the client never holds more than that block) over
each of ``--surfaces``: REST (raw-body ``POST /v1/jobs``, httpx streaming request body with Content-Length) and
gRPC (``CreateJob`` fed by a generator of 1 MiB chunks). The server process's VmRSS (``/proc/PID/status``) is
sampled every 50 ms from a second before the upload to its acknowledgement; reported are the baseline, the peak,
the growth and the throughput (bytes / (acknowledgement - call)). The job is cancelled and deleted after the
acknowledgement. The server spools the upload to disk (fsynced), so it needs that much free space in the temp dir.

Prints tables and writes bench/results/load.json and bench/results/load_latency.png (delivery-latency CDF per
transport). Exits 1 when a watcher lost or duplicated an event or the upload was refused, 2 when a part failed.
Children inherit the niceness: run it under ``nice`` on a shared machine.
"""

from __future__ import annotations

import argparse
import asyncio
import itertools
import json
import multiprocessing as mp
import os
import platform
import resource
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results"
REPO = Path(__file__).resolve().parents[1]
GB = 1e9
MIB = 1 << 20
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))  # for tests.support, the harnesses the tests use too

from tests.support.assets import write_test_glb  # noqa: E402
from tests.support.service import ServerProcess  # noqa: E402

TERMINAL = {"EVENT_DONE", "EVENT_FAILED", "EVENT_CANCELLED"}


# -- watcher processes (module level: they are spawned) ---------------------------------------------------------
def _watch_main(transport: str, count: int, first: int, target: str, url: str, job_id: str, ready, results) -> None:
    try:
        results.put(asyncio.run(_watch_all(transport, count, first, target, url, job_id, ready)))
    except Exception as exc:  # reported to the parent, which fails the run
        import traceback

        results.put({"error": f"{type(exc).__name__}: {exc}", "traceback": traceback.format_exc()})


async def _watch_all(transport: str, count: int, first: int, target: str, url: str, job_id: str, ready) -> dict:
    connected = asyncio.Event()
    pending = [count]

    def got_first() -> None:
        pending[0] -= 1
        if not pending[0]:
            connected.set()

    async def report_ready() -> None:
        await connected.wait()
        ready.put(time.time())

    reporter = asyncio.create_task(report_ready())
    if transport == "sse":
        import httpx

        limits = httpx.Limits(max_connections=None, max_keepalive_connections=None)
        async with httpx.AsyncClient(base_url=url, limits=limits, timeout=httpx.Timeout(60, read=None)) as http:
            rows = await asyncio.gather(*(_watch_sse(http, job_id, got_first) for _ in range(count)))
    else:
        rows = await asyncio.gather(*(_watch_grpc(target, job_id, got_first) for _ in range(count)))
    await reporter
    return {"transport": transport, "watchers": [{"index": first + i, **r} for i, r in enumerate(rows)]}


async def _watch_sse(http, job_id: str, got_first) -> dict:
    from google.protobuf.timestamp_pb2 import Timestamp

    events: list[tuple[int, str, float, float]] = []  # (sequence, type, server time, arrival)
    t0 = time.time()
    async with http.stream("GET", f"/v1/jobs/{job_id}/events") as response:
        response.raise_for_status()
        # The server writes each event as "id", "event" and one "data" line (the JobEvent as JSON): the data
        # line holds everything.
        async for line in response.aiter_lines():
            if not line.startswith("data:"):
                continue
            arrived = time.time()
            e = json.loads(line[5:])
            ts = Timestamp()
            ts.FromJsonString(e["time"])
            events.append((int(e["sequence"]), e["type"], ts.ToNanoseconds() / 1e9, arrived))
            if len(events) == 1:
                got_first()
    return {"t_call": t0, "events": events}


async def _watch_grpc(target: str, job_id: str, got_first) -> dict:
    import grpc

    from nbvh.proto.nbvh.v1 import service_pb2 as pb
    from nbvh.proto.nbvh.v1 import service_pb2_grpc as pb_grpc

    events: list[tuple[int, str, float, float]] = []
    t0 = time.time()
    # A subchannel pool of its own: a connection per watcher (a shared pool would multiplex them all on one).
    async with grpc.aio.insecure_channel(target, options=[("grpc.use_local_subchannel_pool", 1)]) as channel:
        stub = pb_grpc.CompressionServiceStub(channel)
        async for e in stub.WatchJob(pb.WatchJobRequest(id=job_id)):
            arrived = time.time()
            events.append((e.sequence, pb.EventType.Name(e.type), e.time.ToNanoseconds() / 1e9, arrived))
            if len(events) == 1:
                got_first()
    return {"t_call": t0, "events": events}


# -- phase 1 ---------------------------------------------------------------------------------------------------------
def dist(values) -> dict[str, float]:
    v = np.asarray(list(values), dtype=float)
    if not v.size:
        return {"n": 0}
    return {
        "n": int(v.size),
        "p50": float(np.percentile(v, 50)),
        "p90": float(np.percentile(v, 90)),
        "p99": float(np.percentile(v, 99)),
        "max": float(v.max()),
        "min": float(v.min()),
        "mean": float(v.mean()),
    }


def watchers_phase(folder: Path, args: argparse.Namespace) -> dict:
    from nbvh.client import Client
    from nbvh.proto.nbvh.v1 import service_pb2 as pb

    server = ServerProcess(
        folder / "watch-data", "--workers", "1", "--worker-threads", "1", "--max-active-jobs-per-tenant", "1000"
    ).start(timeout=120, ready=True)
    procs: list[Any] = []
    try:
        asset = write_test_glb(folder / "watched.glb", seed=7)
        with Client(server.target) as client:
            job = client.submit(asset, preset="tiny", steps=args.steps)
            ctx = mp.get_context("spawn")
            ready, results = ctx.Queue(), ctx.Queue()
            half = {"sse": args.watchers // 2, "grpc": args.watchers - args.watchers // 2}
            first = 0
            for transport, n in half.items():
                per = [n // args.client_procs + (i < n % args.client_procs) for i in range(args.client_procs)]
                for count in (c for c in per if c):
                    p = ctx.Process(
                        target=_watch_main,
                        args=(transport, count, first, server.target, server.url, job.id, ready, results),
                    )
                    p.start()
                    procs.append(p)
                    first += count
            t_spawned = time.time()
            ready_times = [ready.get(timeout=args.connect_timeout) for _ in procs]
            t_connected = max(ready_times)
            while client.get(job.id).progress.step == 0:  # the clock starts once training does
                if time.time() > t_connected + args.connect_timeout:
                    raise TimeoutError(f"job {job.id} made no training progress in {args.connect_timeout:.0f} s")
                time.sleep(0.2)
            t_ready = time.time()
            print(
                f"{args.watchers} watchers connected {t_connected - t_spawned:.1f} s after the client processes "
                f"were spawned, training started {t_ready - t_connected:.1f} s later; watching for "
                f"{args.duration:.0f} s",
                flush=True,
            )
            time.sleep(args.duration)
            before_cancel = client.get(job.id)
            t_cancel = time.time()
            client.cancel(job.id)
            outs = [results.get(timeout=args.connect_timeout + 120) for _ in procs]
            t_all_ended = time.time()
            full = list(client.watch(job.id))  # the job's whole event list, replayed after it ended
            client.delete(job.id)
        for p in procs:
            p.join(timeout=30)
        errors = [o for o in outs if "error" in o]
        if errors:
            raise RuntimeError(f"a watcher process failed: {errors[0]['error']}\n{errors[0]['traceback']}")
    finally:
        for p in procs:
            if p.is_alive():
                p.kill()
        server.stop()
    expected = [e.sequence for e in full]
    types = {e.sequence: pb.EventType.Name(e.type) for e in full}
    live = [e.sequence for e in full if e.time.ToNanoseconds() / 1e9 >= t_ready]
    per_transport: dict[str, dict] = {}
    problems: list[dict] = []
    for out in outs:
        tr = per_transport.setdefault(out["transport"], {"watchers": 0, "latency_s": [], "received": []})
        for w in out["watchers"]:
            seqs = [e[0] for e in w["events"]]
            tr["watchers"] += 1
            tr["received"].append(len(seqs))
            tr["latency_s"] += [arrived - t for seq, _, t, arrived in w["events"] if t >= t_ready]
            lost = sorted(set(expected) - set(seqs))
            dup = len(seqs) - len(set(seqs))
            unordered = sum(b <= a for a, b in itertools.pairwise(seqs))
            if lost or dup or unordered:
                problems.append(
                    {
                        "transport": out["transport"],
                        "watcher": w["index"],
                        "lost": lost,
                        "lost_types": [types[s] for s in lost],
                        "duplicated": dup,
                        "out_of_order": unordered,
                    }
                )
    summary = {}
    for name, tr in per_transport.items():
        summary[name] = {
            "watchers": tr["watchers"],
            "latency_s": dist(tr["latency_s"]),
            "deliveries_over_1s": int(sum(v > 1.0 for v in tr["latency_s"])),
            "events_per_watcher": dist(tr["received"]),
            "latencies": tr["latency_s"],
        }
    progress_live = sum(types[s] == "EVENT_PROGRESS" for s in live)
    return {
        "watchers": args.watchers,
        "client_procs_per_transport": args.client_procs,
        "duration_s": args.duration,
        "connect_s": t_connected - t_spawned,
        "events_total": len(expected),
        "events_live": len(live),
        "progress_events_live": progress_live,
        "step_at_cancel": before_cancel.progress.step,
        "cancel_to_all_ended_s": t_all_ended - t_cancel,
        "transports": summary,
        "problems": problems,
    }


# -- phase 2 ---------------------------------------------------------------------------------------------------------
def obj_stream(size: int):
    """``size`` bytes of OBJ text, one reused 1 MiB block of vertex lines at a time (the last one cut short)."""
    line = b"v 0.125000 -0.250000 0.500000\n"
    block = line * (MIB // len(line))
    block += b"#" * (MIB - len(block) - 1) + b"\n"
    sent = 0
    while sent < size:
        piece = block if size - sent >= len(block) else block[: size - sent]
        sent += len(piece)
        yield piece


class RssSampler:
    """VmRSS (and VmHWM) of one process from /proc, every ``interval`` seconds, on a thread of its own."""

    def __init__(self, pid: int, interval: float = 0.05):
        self.pid, self.interval = pid, interval
        self.samples: list[tuple[float, int, int]] = []  # (time, VmRSS bytes, VmHWM bytes)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def read(self) -> tuple[int, int]:
        fields = {}
        with open(f"/proc/{self.pid}/status") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key in ("VmRSS", "VmHWM"):
                    fields[key] = int(value.split()[0]) * 1024
        return fields["VmRSS"], fields["VmHWM"]

    def _run(self) -> None:
        while not self._stop.is_set():
            self.samples.append((time.time(), *self.read()))
            self._stop.wait(self.interval)

    def __enter__(self) -> RssSampler:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()


def upload_one(surface: str, server: ServerProcess, size: int) -> dict:
    import grpc
    import httpx

    from nbvh.proto.nbvh.v1 import service_pb2 as pb
    from nbvh.proto.nbvh.v1 import service_pb2_grpc as pb_grpc

    preset, steps = "tiny", 40
    assert server.proc is not None
    with RssSampler(server.proc.pid) as rss:
        time.sleep(1.0)  # the baseline
        t_call = time.time()
        if surface == "rest":
            with httpx.Client(base_url=server.url, timeout=httpx.Timeout(60, read=600)) as http:
                r = http.post(
                    "/v1/jobs",
                    content=obj_stream(size),
                    params={"filename": "load.obj", "spec": json.dumps({"preset": preset, "steps": steps})},
                    headers={"content-type": "application/octet-stream", "content-length": str(size)},
                )
                t_ack = time.time()
                body = r.json()
                if r.status_code != 201:
                    raise RuntimeError(f"REST upload refused: {r.status_code} {body}")
                job_id, stored = body["id"], int(body["asset_size"])
        else:
            header = pb.UploadHeader(spec=pb.JobSpec(preset=preset, steps=steps), filename="load.obj", size=size)

            def requests():
                yield pb.CreateJobRequest(header=header)
                for piece in obj_stream(size):
                    yield pb.CreateJobRequest(chunk=piece)

            with grpc.insecure_channel(server.target) as channel:
                job = pb_grpc.CompressionServiceStub(channel).CreateJob(requests(), timeout=600)
            t_ack = time.time()
            job_id, stored = job.id, job.asset_size
        time.sleep(0.5)  # and after
    with httpx.Client(base_url=server.url, timeout=60) as http:
        http.post(f"/v1/jobs/{job_id}:cancel")
        http.delete(f"/v1/jobs/{job_id}").raise_for_status()
    before = [s[1] for s in rss.samples if s[0] < t_call]
    during = [s for s in rss.samples if t_call <= s[0] <= t_ack + 0.5]
    baseline = int(np.median(before))
    peak = max(s[1] for s in during)
    return {
        "surface": surface,
        "bytes": size,
        "stored_bytes": stored,
        "seconds": t_ack - t_call,
        "mb_per_s": size / 1e6 / (t_ack - t_call),
        "rss_baseline_mb": baseline / 1e6,
        "rss_peak_mb": peak / 1e6,
        "rss_growth_mb": (peak - baseline) / 1e6,
        "hwm_before_mb": rss.samples[0][2] / 1e6,
        "hwm_after_mb": rss.samples[-1][2] / 1e6,
        "samples": len(rss.samples),
        "rss_trace_mb": [(round(t - t_call, 3), round(r / 1e6, 1)) for t, r, _ in rss.samples],
    }


def upload_phase(folder: Path, args: argparse.Namespace) -> list[dict]:
    size = int(args.upload_gb * GB)
    limit = max(2 << 30, size + MIB)
    server = ServerProcess(
        folder / "upload-data",
        "--workers",
        "0",
        "--max-upload-bytes",
        str(limit),
        "--max-active-jobs-per-tenant",
        "1000",
    ).start(timeout=120, ready=True)
    try:
        return [upload_one(surface, server, size) for surface in args.surfaces.split(",")]
    finally:
        server.stop()


# -- output ----------------------------------------------------------------------------------------------------------
def plot(watch: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for name, tr in watch["transports"].items():
        v = np.sort(np.asarray(tr["latencies"]) * 1e3)
        if v.size:
            ax.plot(v, np.arange(1, v.size + 1) / v.size, label=f"{name} ({tr['watchers']} watchers)")
    ax.set_xscale("log")
    ax.set_xlabel("delivery latency, server event time to watcher (ms)")
    ax.set_ylabel("fraction of deliveries")
    ax.set_title(f"{watch['watchers']} watchers of one job, one embedded replica")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def print_tables(watch: dict | None, uploads: list[dict]) -> None:
    from rich.console import Console
    from rich.table import Table

    console = Console(width=130)
    if watch:
        t = Table(
            title=f"Watchers: {watch['watchers']} on one job, {watch['events_live']} events recorded while all "
            f"were connected ({watch['progress_events_live']} progress), {watch['duration_s']:.0f} s"
        )
        for col in (
            "transport",
            "watchers",
            "deliveries",
            "p50 ms",
            "p90 ms",
            "p99 ms",
            "max ms",
            "> 1 s",
            "events/watcher",
        ):
            t.add_column(col, justify="right")
        for name, tr in watch["transports"].items():
            lat, got = tr["latency_s"], tr["events_per_watcher"]
            cells = [f"{lat[k] * 1e3:.1f}" for k in ("p50", "p90", "p99", "max")] if lat["n"] else ["-"] * 4
            t.add_row(
                name,
                str(tr["watchers"]),
                str(lat["n"]),
                *cells,
                str(tr["deliveries_over_1s"]),
                f"{got['mean']:.1f} (min {got['min']:.0f})",
            )
        console.print(t)
        console.print(
            f"connect: {watch['connect_s']:.1f} s for all; cancel to the last watcher's end: "
            f"{watch['cancel_to_all_ended_s']:.2f} s; job events in all: {watch['events_total']}; "
            f"watchers with lost / duplicated / reordered events: {len(watch['problems'])}"
        )
        for p in watch["problems"][:10]:
            console.print(f"  [red]{p}[/red]")
    if uploads:
        t = Table(title="Streamed upload to one replica (no worker slots), server VmRSS sampled every 50 ms")
        for col in ("surface", "GB", "seconds", "MB/s", "RSS before MB", "RSS peak MB", "growth MB"):
            t.add_column(col, justify="right")
        for u in uploads:
            t.add_row(
                u["surface"],
                f"{u['bytes'] / GB:.2f}",
                f"{u['seconds']:.1f}",
                f"{u['mb_per_s']:.0f}",
                f"{u['rss_baseline_mb']:.0f}",
                f"{u['rss_peak_mb']:.0f}",
                f"{u['rss_growth_mb']:.1f}",
            )
        console.print(t)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--watchers", type=int, default=500, help="concurrent watchers, half SSE, half gRPC (0: skip)")
    parser.add_argument("--duration", type=float, default=25.0, help="seconds of watching once all are connected")
    parser.add_argument("--steps", type=int, default=200_000, help="the watched job's steps (it is cancelled first)")
    parser.add_argument("--client-procs", type=int, default=1, help="watcher processes per transport")
    parser.add_argument("--connect-timeout", type=float, default=180.0, help="seconds for every watcher to connect")
    parser.add_argument("--upload-gb", type=float, default=2.0, help="upload size, GB (10^9 bytes; 0: skip)")
    parser.add_argument("--surfaces", default="rest,grpc", help="upload over these, in order: rest, grpc")
    parser.add_argument("--out", type=Path, default=RESULTS / "load.json")
    args = parser.parse_args()
    if args.watchers < 0 or args.client_procs < 1 or not set(args.surfaces.split(",")) <= {"rest", "grpc"}:
        parser.error("--watchers >= 0, --client-procs >= 1, --surfaces from rest,grpc")
    watch, uploads = None, []
    try:
        with tempfile.TemporaryDirectory(prefix="nbvh-load-") as tmp:
            if args.watchers:
                watch = watchers_phase(Path(tmp), args)
            if args.upload_gb > 0:
                uploads = upload_phase(Path(tmp), args)
    except Exception as exc:
        import traceback

        traceback.print_exc()
        print(f"failed: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 2
    print_tables(watch, uploads)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    if watch:
        plot(watch, args.out.with_name(args.out.stem + "_latency.png"))
        for tr in watch["transports"].values():
            tr.pop("latencies")
    result = {
        "bench": "load",
        "when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "load_avg": os.getloadavg()},
        "args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        "client_max_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e3,
        "watchers": watch,
        "uploads": uploads,
    }
    args.out.write_text(json.dumps(result, indent=1))
    print(f"wrote {args.out}")
    bad = bool(watch and watch["problems"])
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
