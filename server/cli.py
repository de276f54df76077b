"""``nbvh-server``: run the service, manage API tokens and webhooks, sweep expired jobs, run the end-to-end demo."""

from __future__ import annotations

import argparse
import asyncio
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

from rich.console import Console
from rich.table import Table

from nbvh.client.command_line import CommandLine
from nbvh.client.jobs_cli import add_webhook_flags
from nbvh.proto.webhooks import DEFAULT_EVENTS
from nbvh.server.config import ENV_PREFIX, ServerConfig
from nbvh.worker import settings

console = Console()


def _add_config_flags(p: argparse.ArgumentParser, names: Sequence[str] | None = None) -> None:
    """Flags for the ServerConfig fields ``names`` (default: all), each with its field's documentation."""
    settings.add_flags(p, ServerConfig, ENV_PREFIX, names)


def config_from_args(args: argparse.Namespace) -> ServerConfig:
    return ServerConfig.from_env(**settings.flag_values(args, ServerConfig))


def cmd_serve(args: argparse.Namespace) -> int:
    from nbvh.server.app import serve_forever

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    asyncio.run(serve_forever(config_from_args(args), args.ports_file))
    return 0


def _store(args: argparse.Namespace):
    from nbvh.server.store.jobs import JobStore

    config = config_from_args(args)
    Path(config.data_dir).mkdir(parents=True, exist_ok=True)
    return JobStore(config.database)


def cmd_token_create(args: argparse.Namespace) -> int:
    from nbvh.server.auth import create_token

    token = create_token(_store(args), args.tenant, args.description)
    if args.quiet:
        print(token.secret)
    else:
        console.print(
            f"token [bold]{token.id}[/bold] for tenant [bold]{token.tenant}[/bold] "
            "(shown once; only its hash is stored):"
        )
        print(token.secret)
    return 0


def cmd_token_list(args: argparse.Namespace) -> int:
    import datetime

    table = Table("id", "tenant", "created", "revoked", "description")
    for t in _store(args).tokens():
        stamp = lambda s: datetime.datetime.fromtimestamp(s).isoformat(timespec="seconds") if s else ""  # noqa: E731
        table.add_row(t.id, t.tenant, stamp(t.created), stamp(t.revoked), t.description)
    console.print(table)
    return 0


def cmd_token_revoke(args: argparse.Namespace) -> int:
    if not _store(args).revoke_token(args.id):
        console.print(f"[red]error:[/red] no active token {args.id!r}")
        return 1
    console.print(f"revoked token {args.id}")
    return 0


def _hooks(args: argparse.Namespace):
    from nbvh.server.store.webhooks import WebhookStore

    return WebhookStore(_store(args))


def cmd_hooks_add(args: argparse.Namespace) -> int:
    from nbvh.server.webhooks import check_destination

    check_destination(args.url, config_from_args(args).webhook_allow_private)
    events = tuple(args.event or DEFAULT_EVENTS)
    made, secret = _hooks(args).add(args.tenant, args.url, events, args.description)
    if args.quiet:
        print(made.id, secret)
    else:
        console.print(f"webhook [bold]{made.id}[/bold] for tenant [bold]{made.tenant}[/bold]: {' '.join(made.events)}")
        console.print("its signing secret (shown once; verify webhook-signature with it):")
        print(secret)
    return 0


def cmd_hooks_list(args: argparse.Namespace) -> int:
    table = Table("id", "url", "events", "description")
    for hook in _hooks(args).subscriptions(args.tenant):
        table.add_row(hook.id, hook.url, " ".join(hook.events), hook.description)
    console.print(table)
    return 0


def cmd_hooks_remove(args: argparse.Namespace) -> int:
    if not _hooks(args).remove(args.tenant, args.id):
        console.print(f"[red]error:[/red] tenant {args.tenant!r} has no webhook {args.id!r}")
        return 1
    console.print(f"removed webhook {args.id} and its deliveries")
    return 0


def cmd_hooks_deliveries(args: argparse.Namespace) -> int:
    table = Table("message", "type", "webhook", "state", "attempts", "last")
    for d in _hooks(args).deliveries(args.tenant, args.hook, args.limit):
        last = d.log[-1] if d.log else {}
        table.add_row(
            d.msg_id,
            d.event_type,
            d.webhook_id,
            d.state,
            str(d.attempts),
            last.get("error") or str(last.get("status", "")),
        )
    console.print(table)
    return 0


def cmd_cleanup(args: argparse.Namespace) -> int:
    from nbvh.server.core import ServiceCore

    core = ServiceCore(config_from_args(args))
    removed = core.cleanup()
    console.print(f"removed {removed} expired jobs and every unreferenced blob")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from nbvh.server.demo import run_demo

    return run_demo(Path(args.out), args.preset, quiet=args.quiet)


def build_parser() -> argparse.ArgumentParser:
    parser = CommandLine(prog="nbvh-server", description="nbvh compression service")
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("serve", help="serve gRPC and REST until SIGINT/SIGTERM")
    _add_config_flags(p)
    p.add_argument("--ports-file", type=Path, help="write the bound ports as JSON here once serving")
    p.set_defaults(func=cmd_serve)

    token = sub.add_parser("token", help="create, list and revoke API tokens").add_subparsers(
        dest="token_command", required=True
    )
    p = token.add_parser("create", help="create a token for a tenant and print it (once)")
    p.add_argument("--tenant", required=True)
    p.add_argument("--description", default="")
    _add_config_flags(p, ("data_dir", "database_url"))
    p.set_defaults(func=cmd_token_create)
    p = token.add_parser("list", help="list tokens (never their secrets)")
    _add_config_flags(p, ("data_dir", "database_url"))
    p.set_defaults(func=cmd_token_list)
    p = token.add_parser("revoke", help="revoke a token by id")
    p.add_argument("id")
    _add_config_flags(p, ("data_dir", "database_url"))
    p.set_defaults(func=cmd_token_revoke)

    hooks = sub.add_parser("hooks", help="a tenant's webhooks: add, list, remove, the delivery log").add_subparsers(
        dest="hooks_command", required=True
    )
    p = hooks.add_parser("add", help="subscribe a URL to a tenant's job events and print its signing secret (once)")
    p.add_argument("--tenant", required=True)
    p.add_argument("--url", required=True)
    add_webhook_flags(p)
    _add_config_flags(p, ("data_dir", "database_url", "webhook_allow_private"))
    p.set_defaults(func=cmd_hooks_add)
    for name, func, text in (
        ("list", cmd_hooks_list, "list a tenant's webhooks (never their secrets)"),
        ("remove", cmd_hooks_remove, "remove a webhook and its deliveries"),
        ("deliveries", cmd_hooks_deliveries, "a tenant's delivery log, newest first"),
    ):
        p = hooks.add_parser(name, help=text)
        p.add_argument("--tenant", required=True)
        if name == "remove":
            p.add_argument("id")
        if name == "deliveries":
            p.add_argument("--hook", default="", help="only this webhook's")
            p.add_argument("--limit", type=int, default=50)
        _add_config_flags(p, ("data_dir", "database_url"))
        p.set_defaults(func=func)

    p = sub.add_parser("cleanup", help="delete expired jobs and unreferenced blobs now")
    _add_config_flags(p, ("data_dir", "database_url", "retention_s"))
    p.set_defaults(func=cmd_cleanup)

    p = sub.add_parser("demo", help="main job: embedded server, submit the sample asset, watch, download, query")
    p.add_argument("--out", default="out/demo", help="output folder (server data, bundle, preview)")
    p.add_argument("--preset", default="fast")
    p.set_defaults(func=cmd_demo)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, RuntimeError) as exc:
        console.print(f"[red]error:[/red] {exc}")
        return 2


if __name__ == "__main__":
    sys.exit(main())
