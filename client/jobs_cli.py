"""``nbvh submit``, ``nbvh jobs ...`` and ``nbvh hooks ...``: the service from the command line.

Server and token come from ``--server`` / ``--token``, else ``NBVH_SERVER`` / ``NBVH_TOKEN``, else the config
file's profile (see nbvh.client.api.settings). Exit status: 0 success, 1 the job failed or was cancelled,
2 a usage or API error, 3 ``--wait`` was interrupted (the job keeps running on the server).
"""

from __future__ import annotations

import argparse
import datetime
import json
from pathlib import Path

from google.protobuf import json_format
from rich.console import Console
from rich.progress import (
    BarColumn,
    DownloadColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
    TransferSpeedColumn,
)
from rich.table import Table

from nbvh.client.api.errors import ApiError
from nbvh.client.import_report_view import report_rows
from nbvh.client.spec_flags import add_import_flags, add_knob_flags, import_values, knob_values
from nbvh.proto import scene_mode
from nbvh.proto.nbvh.v1 import service_pb2 as pb
from nbvh.proto.webhooks import WEBHOOK_EVENT_NAMES

console = Console(stderr=True, soft_wrap=True)  # no hard wraps: paths and ids stay greppable
out = Console()
EXIT_JOB_FAILED, EXIT_INTERRUPTED, EXIT_TIMEOUT = 1, 3, 4


def _client(args: argparse.Namespace):
    from nbvh.client.api import Client

    return Client(args.server, args.token, profile=args.profile, ca_file=args.ca_file)


def _state(job: pb.Job) -> str:
    return pb.JobState.Name(job.state)


def _when(ts) -> str:
    if not ts.seconds:
        return ""
    return datetime.datetime.fromtimestamp(ts.seconds).isoformat(sep=" ", timespec="seconds")


def _labels(pairs: list[str]) -> dict[str, str]:
    labels = {}
    for pair in pairs or []:
        key, sep, value = pair.partition("=")
        if not sep:
            raise ValueError(f"--label {pair!r}: use key=value")
        labels[key] = value
    return labels


def _transfer_bar(quiet: bool) -> Progress:
    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        DownloadColumn(),
        TransferSpeedColumn(),
        TimeRemainingColumn(),
        console=console,
        disable=quiet,
        transient=False,
    )


def _training_bar(quiet: bool) -> Progress:
    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        TextColumn("{task.completed}/{task.total}"),
        TextColumn("{task.fields[info]}"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=console,
        disable=quiet,
        transient=False,
    )


def watch_with_progress(client, job_id: str, quiet: bool, after: int = 0, timeout_s: float | None = None) -> pb.Job:
    """Follow the job's events with a progress bar (training steps, losses, nodes, ETA) until it ends (or
    ``timeout_s`` passes: ApiError DEADLINE_EXCEEDED)."""
    with _training_bar(quiet) as bar:
        task = bar.add_task("queued", total=None, info="")
        for event in client.watch(job_id, after, timeout_s=timeout_s):
            if event.type == pb.EVENT_PROGRESS:
                p = event.progress
                losses = "  ".join(f"{k} {v:.4f}" for k, v in sorted(p.losses.items()))
                bar.update(
                    task,
                    description="training",
                    total=p.total_steps,
                    completed=p.step,
                    info=f"nodes {p.nodes}  lod {p.lod}  {losses}",
                )
            else:
                name = pb.Stage.Name(event.stage).removeprefix("STAGE_").lower().replace("_", " ")
                bar.update(task, description=name, info=event.message[:80])
                if quiet:
                    console.print(f"[{event.sequence}] {name}: {event.message}")
    return client.get(job_id)


def _finish(client, job: pb.Job, output: Path | None, quiet: bool) -> int:
    if job.state != pb.SUCCEEDED:
        console.print(f"[red]job {job.id} {_state(job)}[/red]: {job.error.code}: {job.error.message}")
        return EXIT_JOB_FAILED
    b = job.bundle
    detail = (
        f"scene package, {b.prototypes} prototypes, {b.instances:,} instances"
        if b.scene_package
        else f"{b.cut_nodes:,} cut nodes, held-out hit agreement {b.hit_agreement:.2%}"
    )
    console.print(
        f"job {job.id} SUCCEEDED{' (cached)' if job.cached else ''}: {b.size:,} bytes, {b.ratio:.1f}x, {detail}"
    )
    if output is not None:
        _download(client, job.id, output, quiet)
    return 0


def _download(client, job_id: str, output: Path, quiet: bool) -> Path:
    if output.is_dir():
        output = output / scene_mode.result_filename(job_id, client.get(job_id).bundle)
    with _transfer_bar(quiet) as bar:
        task = bar.add_task("download", total=None)
        path = client.download(
            job_id, output, on_progress=lambda done, total: bar.update(task, completed=done, total=total)
        )
    console.print(f"result written to {path} (sha256 verified)")
    return path


def _timed_out(job_id: str, timeout_s: float) -> int:
    console.print(
        f"[yellow]gave up watching after {timeout_s:g} s[/yellow]; job {job_id} keeps running "
        f"(nbvh jobs watch {job_id})"
    )
    return EXIT_TIMEOUT


def add_webhook_flags(parser: argparse.ArgumentParser) -> None:
    """``--event`` (repeatable) and ``--description`` of a new webhook: ``nbvh hooks add`` and the operator's
    ``nbvh-server hooks add``."""
    parser.add_argument(
        "--event",
        action="append",
        choices=WEBHOOK_EVENT_NAMES,
        help="an event type (repeat for more; default: succeeded, failed, cancelled)",
    )
    parser.add_argument("--description", default="")


def cmd_submit(args: argparse.Namespace) -> int:
    with _client(args) as client:
        size = args.asset.stat().st_size if args.asset.is_file() else None
        with _transfer_bar(args.quiet) as bar:
            task = bar.add_task("upload", total=size)
            job = client.submit(
                args.asset,
                root_file=args.root_file or "",
                name=args.name or "",
                labels=_labels(args.label),
                **import_values(args),
                dry_run=args.dry_run,
                scene_mode=args.scene_mode,
                request_id=args.request_id,
                **knob_values(args),
                on_upload=lambda sent, total: bar.update(task, completed=sent, total=total),
            )
        if args.dry_run:
            return _dry_run_report(client, job, args)
        if args.json and not (args.wait or args.output):
            print(json_format.MessageToJson(job, preserving_proto_field_name=True))
            return 0
        console.print(f"submitted job [bold]{job.id}[/bold] ({_state(job)}{', cached' if job.cached else ''})")
        if not (args.wait or args.output):
            print(job.id)
            return 0
        try:
            job = watch_with_progress(client, job.id, args.quiet, timeout_s=args.timeout) if not job.done else job
        except KeyboardInterrupt:
            console.print(f"stopped watching; job {job.id} keeps running (nbvh jobs watch {job.id})")
            return EXIT_INTERRUPTED
        except ApiError as exc:
            if exc.status != "DEADLINE_EXCEEDED":
                raise
            return _timed_out(job.id, args.timeout)
        code = _finish(client, job, args.output, args.quiet)
        if args.json:
            print(json_format.MessageToJson(job, preserving_proto_field_name=True))
        return code


def _dry_run_report(client, job: pb.Job, args: argparse.Namespace) -> int:
    """Wait for a dry-run job and print its import report (a table, or with --json the report itself)."""
    try:
        job = watch_with_progress(client, job.id, args.quiet, timeout_s=args.timeout) if not job.done else job
    except ApiError as exc:
        if exc.status != "DEADLINE_EXCEEDED":
            raise
        return _timed_out(job.id, args.timeout)
    if job.state != pb.SUCCEEDED:
        return _finish(client, job, None, args.quiet)
    report = json.loads(client.report(job.id).metrics_json)["import_report"]
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    table = Table(title=f"nbvh dry run {job.id}: {job.asset_filename}", show_header=False)
    for label, text in report_rows(report):
        table.add_row(label, text)
    Console().print(table)
    return 0


def cmd_list(args: argparse.Namespace) -> int:
    with _client(args) as client:
        jobs = list(client.list(filter=args.filter or "", limit=args.limit))
    if args.json:
        print(json.dumps([json_format.MessageToDict(j, preserving_proto_field_name=True) for j in jobs], indent=2))
        return 0
    table = Table("id", "name", "state", "stage", "progress", "created", "bundle")
    for job in jobs:
        p = job.progress
        progress = f"{p.step}/{p.total_steps}" if p.total_steps else ""
        bundle = f"{job.bundle.size:,} B, {job.bundle.ratio:.1f}x" if job.state == pb.SUCCEEDED else job.error.code
        table.add_row(
            job.id,
            job.spec.display_name,
            _state(job),
            pb.Stage.Name(job.stage).removeprefix("STAGE_").lower(),
            progress,
            _when(job.create_time),
            bundle,
        )
    out.print(table)
    return 0


def cmd_show(args: argparse.Namespace) -> int:
    with _client(args) as client:
        job = client.get(args.id)
    print(json_format.MessageToJson(job, preserving_proto_field_name=True))
    return 0


def cmd_watch(args: argparse.Namespace) -> int:
    with _client(args) as client:
        try:
            job = watch_with_progress(client, args.id, args.quiet, args.after, timeout_s=args.timeout)
        except KeyboardInterrupt:
            return EXIT_INTERRUPTED
        except ApiError as exc:
            if exc.status != "DEADLINE_EXCEEDED":
                raise
            return _timed_out(args.id, args.timeout)
        return _finish(client, job, args.output, args.quiet)


def cmd_cancel(args: argparse.Namespace) -> int:
    with _client(args) as client:
        job = client.cancel(args.id)
    console.print(f"job {job.id} {_state(job)}")
    return 0


def cmd_delete(args: argparse.Namespace) -> int:
    with _client(args) as client:
        client.delete(args.id)
    console.print(f"job {args.id} deleted")
    return 0


def cmd_download(args: argparse.Namespace) -> int:
    with _client(args) as client:
        _download(client, args.id, args.output, args.quiet)
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    with _client(args) as client:
        report = client.report(args.id)
    args.output.mkdir(parents=True, exist_ok=True)
    (args.output / "metrics.json").write_text(report.metrics_json)
    for image in report.images:
        (args.output / image.name).write_bytes(image.data)
    console.print(f"metrics.json and {len(report.images)} image(s) written to {args.output}")
    return 0


def cmd_hooks_add(args: argparse.Namespace) -> int:
    with _client(args) as client:
        made = client.add_webhook(args.url, args.event or (), args.description)
    if args.quiet:
        print(made.webhook.id, made.secret)
        return 0
    console.print(f"webhook [bold]{made.webhook.id}[/bold]: {' '.join(made.webhook.events)} -> {made.webhook.url}")
    console.print("its signing secret (shown once; verify webhook-signature with it):")
    print(made.secret)
    return 0


def cmd_hooks_list(args: argparse.Namespace) -> int:
    with _client(args) as client:
        hooks = client.webhooks()
    table = Table("id", "url", "events", "created", "description")
    for hook in hooks:
        table.add_row(hook.id, hook.url, " ".join(hook.events), _when(hook.create_time), hook.description)
    out.print(table)
    return 0


def cmd_hooks_remove(args: argparse.Namespace) -> int:
    with _client(args) as client:
        client.remove_webhook(args.id)
    console.print(f"removed webhook {args.id}")
    return 0


def cmd_hooks_deliveries(args: argparse.Namespace) -> int:
    with _client(args) as client:
        deliveries = client.webhook_deliveries(args.hook or "", args.limit)
    if args.json:
        rows = [json_format.MessageToDict(d, preserving_proto_field_name=True) for d in deliveries]
        print(json.dumps(rows, indent=2))
        return 0
    table = Table("message", "type", "webhook", "state", "attempts", "last")
    for d in deliveries:
        last = d.log[-1] if d.log else None
        outcome = (last.error or str(last.status)) if last else ""
        table.add_row(d.message_id, d.event_type, d.webhook_id, d.state, str(d.attempts), outcome)
    out.print(table)
    return 0


def add_commands(sub) -> None:
    conn = argparse.ArgumentParser(add_help=False)
    conn.add_argument("--server", help="host:port, grpc://host:port or grpcs://host:port (env NBVH_SERVER)")
    conn.add_argument("--token", help="API token (env NBVH_TOKEN)")
    conn.add_argument("--profile", help="config-file profile (env NBVH_PROFILE; default 'default')")
    conn.add_argument("--ca-file", help="CA certificate (PEM) for a TLS server")

    p = sub.add_parser(
        "submit", parents=[conn], help="upload an asset (file, or folder with --root-file) and create a compression job"
    )
    p.add_argument("asset", type=Path)
    p.add_argument("--root-file", help="for a folder or .zip: the asset file inside it")
    add_knob_flags(p, check_ranges=False)  # the server checks ranges: it may accept more than this client knows
    add_import_flags(p)
    p.add_argument(
        "--dry-run",
        action="store_true",
        help="import only: wait for the service's import of the asset and print its report (counts, units, "
        "variant sets, warnings); no training, no bundle",
    )
    p.add_argument(
        "--scene-mode",
        choices=tuple(scene_mode.MODES),
        help="flatten (default): one bundle over every triangle; per-prototype: a scene package (.scene.zip: one "
        "bundle per repeated piece worth compressing, the others kept as triangles, the instances placed)",
    )
    p.add_argument("--name", help="display name (default: the file name)")
    p.add_argument("--label", action="append", metavar="KEY=VALUE", help="repeatable")
    p.add_argument(
        "--request-id",
        metavar="ID",
        help="this submission's id (default: a new UUID): running the command again with the same id "
        "and asset returns the job the first run created instead of a second one",
    )
    p.add_argument("--wait", action="store_true", help="follow the job with a progress bar until it ends")
    p.add_argument("-o", "--output", type=Path, help="download the bundle here when done (implies --wait)")
    p.add_argument(
        "--timeout",
        type=float,
        metavar="SECONDS",
        help="with --wait: stop watching after this long, exit status 4 (the job keeps running)",
    )
    p.add_argument("--json", action="store_true", help="print the job as JSON")
    p.set_defaults(func=cmd_submit)

    hooks = sub.add_parser("hooks", help="webhooks: push this tenant's job events to a URL").add_subparsers(
        dest="hooks_command", required=True
    )
    p = hooks.add_parser("add", parents=[conn], help="subscribe a URL and print its signing secret (once)")
    p.add_argument("url")
    add_webhook_flags(p)
    p.set_defaults(func=cmd_hooks_add)
    p = hooks.add_parser("list", parents=[conn], help="this tenant's webhooks (never their secrets)")
    p.set_defaults(func=cmd_hooks_list)
    p = hooks.add_parser("remove", parents=[conn], help="remove a webhook and its delivery log")
    p.add_argument("id")
    p.set_defaults(func=cmd_hooks_remove)
    p = hooks.add_parser("deliveries", parents=[conn], help="the delivery log, newest first")
    p.add_argument("--hook", help="only this webhook's")
    p.add_argument("--limit", type=int, default=50)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_hooks_deliveries)

    jobs = sub.add_parser("jobs", help="list, show, watch, cancel, delete, download jobs").add_subparsers(
        dest="jobs_command", required=True
    )
    p = jobs.add_parser("list", parents=[conn], help="jobs, newest first")
    p.add_argument("--filter", help='e.g. "state=RUNNING label.shot=sq010"')
    p.add_argument("--limit", type=int, default=100)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_list)
    p = jobs.add_parser("show", parents=[conn], help="one job as JSON")
    p.add_argument("id")
    p.set_defaults(func=cmd_show)
    p = jobs.add_parser("watch", parents=[conn], help="follow a job's progress until it ends")
    p.add_argument("id")
    p.add_argument("--after", type=int, default=0, help="replay only events after this sequence number")
    p.add_argument(
        "--timeout",
        type=float,
        metavar="SECONDS",
        help="stop watching after this long, exit status 4 (the job keeps running)",
    )
    p.add_argument("-o", "--output", type=Path, help="download the bundle when done")
    p.set_defaults(func=cmd_watch)
    p = jobs.add_parser("cancel", parents=[conn])
    p.add_argument("id")
    p.set_defaults(func=cmd_cancel)
    p = jobs.add_parser("delete", parents=[conn])
    p.add_argument("id")
    p.set_defaults(func=cmd_delete)
    p = jobs.add_parser("download", parents=[conn], help="fetch the bundle (resumes an interrupted download)")
    p.add_argument("id")
    p.add_argument("-o", "--output", type=Path, default=Path("."), help="file or folder")
    p.set_defaults(func=cmd_download)
    p = jobs.add_parser("report", parents=[conn], help="fetch metrics.json and preview images")
    p.add_argument("id")
    p.add_argument("-o", "--output", type=Path, default=Path("."), help="folder")
    p.set_defaults(func=cmd_report)
