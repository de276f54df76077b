"""The README's main command: the whole product on one machine, as a pipeline TD would use it.

Starts the embedded server (SQLite, local blobs, a worker process), submits the sample asset through the
Python API client with an upload bar and a live training bar from the event stream, downloads the bundle,
queries it with the runtime (camera rays, checked against Embree on the original) and prints the summary.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from nbvh.client import Client
from nbvh.client.query import NeuralBVH
from nbvh.proto.nbvh.v1 import service_pb2 as pb
from nbvh.server.app import BackgroundServer
from nbvh.server.config import ServerConfig

console = Console()


def run_demo(out: Path, preset: str = "fast", quiet: bool = False) -> int:
    from nbvh.worker.assets import load_asset
    from nbvh.worker.fidelity.render import NeuralTracer, TriangleTracer, orbit_cameras, render
    from nbvh.worker.oracle import EmbreeOracle
    from nbvh.worker.sample_asset import write_sample_asset

    out.mkdir(parents=True, exist_ok=True)
    files = write_sample_asset(out / "sample")
    config = ServerConfig(data_dir=out / "server", grpc_port=0, http_port=0)
    with BackgroundServer(config) as endpoints:
        console.print(
            f"embedded server: gRPC {endpoints.grpc_target}, REST {endpoints.http_url} (data in {config.data_dir})"
        )
        with Client(endpoints.grpc_target) as client:
            job, elapsed = _submit_and_watch(client, files.glb, preset, quiet)
            if job.state != pb.SUCCEEDED:
                console.print(
                    f"[red]job {job.id} {pb.JobState.Name(job.state)}:[/red] {job.error.code}: {job.error.message}"
                )
                return 1
            bundle_path = client.download(job.id, out / "sample_scene.nbvh")
            report = client.report(job.id)
        for image in report.images:
            (out / image.name).write_bytes(image.data)

    # Query the downloaded bundle as a renderer would, next to Embree on the original triangles.
    runtime = NeuralBVH.open(bundle_path)
    scene = load_asset(files.glb).scene
    camera = orbit_cameras(scene.bounds(), "Y", views=1, width=320, height=240)[0]
    t = time.perf_counter()
    neural = render(NeuralTracer(runtime), camera)
    query_s = time.perf_counter() - t
    reference = render(TriangleTracer(EmbreeOracle(scene)), camera)
    agreement = float(np.mean(neural.hit == reference.hit))

    table = Table(title=f"job {job.id}", show_header=False)
    for key, value in (
        ("asset", f"{files.glb.name}: {job.bundle.triangles:,} triangles, {job.asset_size / 1e6:.2f} MB"),
        ("submit -> bundle", f"{elapsed:.1f} s (preset {preset}, {job.attempts} worker run)"),
        ("bundle", f"{bundle_path} ({job.bundle.size / 1e6:.3f} MB, sha256 {job.bundle.sha256[:12]}...)"),
        (
            "compression",
            f"{job.bundle.ratio:.1f}x the original's in-memory size ({job.bundle.original_bytes / 1e6:.2f} MB)",
        ),
        ("cut nodes", f"{job.bundle.cut_nodes:,}"),
        ("held-out hit agreement", f"{job.bundle.hit_agreement:.2%}"),
        (
            "camera query",
            f"{neural.hit.size:,} rays in {query_s:.2f} s ({runtime.backend} backend); "
            f"{agreement:.2%} agree with Embree on hit/miss",
        ),
        ("preview", ", ".join(str(out / i.name) for i in report.images) or "none"),
    ):
        table.add_row(key, value)
    console.print(table)
    return 0


def _submit_and_watch(client: Client, asset: Path, preset: str, quiet: bool) -> tuple[pb.Job, float]:
    """Upload with a progress bar, then follow training from the job's events; the final job and the seconds."""
    with _bars(quiet) as bars:
        upload = bars.add_task("upload", total=asset.stat().st_size, info="")
        t0 = time.perf_counter()
        job = client.submit(
            asset,
            preset=preset,
            name="sample scene",
            labels={"source": "demo"},
            on_upload=lambda sent, total: bars.update(upload, completed=sent, total=total),
        )
        train = bars.add_task("train", total=None, info=pb.JobState.Name(job.state).lower())

        def show(event: pb.JobEvent) -> None:
            if event.type == pb.EVENT_PROGRESS:
                p = event.progress
                loss = sum(p.losses.values())
                bars.update(
                    train,
                    total=p.total_steps,
                    completed=p.step,
                    info=f"loss {loss:.4f}  nodes {p.nodes}  lod {p.lod}  eta {p.eta_seconds:.0f}s",
                )
            else:
                bars.update(train, info=event.message[:60])

        job = client.wait(job.id, on_event=show)
        if job.state == pb.SUCCEEDED:
            bars.update(train, completed=job.progress.total_steps or 1, total=job.progress.total_steps or 1)
    return job, time.perf_counter() - t0


def _bars(quiet: bool) -> Progress:
    columns = [
        TextColumn("[bold]{task.description:>6}"),
        BarColumn(),
        TextColumn("{task.percentage:>5.1f}%"),
        TextColumn("{task.fields[info]}"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
    ]
    return Progress(*columns, console=console, disable=quiet)
