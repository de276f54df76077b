"""The three command lines take the same global flags, before or after any subcommand name, at any depth."""

import pytest

from nbvh.client.cli import build_parser as nbvh_parser
from nbvh.server.cli import build_parser as server_parser
from nbvh.worker.cli import build_parser as worker_parser

COMMANDS = [
    (nbvh_parser, ["submit", "a.glb"]),
    (nbvh_parser, ["jobs", "list"]),
    (nbvh_parser, ["inspect", "b.nbvh"]),
    (worker_parser, ["compress", "a.glb", "-o", "b.nbvh"]),
    (worker_parser, ["serve"]),
    (server_parser, ["token", "create", "--tenant", "t"]),
    (server_parser, ["demo"]),
    (server_parser, ["serve"]),
]


@pytest.mark.parametrize("build, argv", COMMANDS, ids=lambda v: " ".join(v) if isinstance(v, list) else "")
def test_quiet_before_or_after_the_subcommand(build, argv):
    assert build().parse_args(argv).quiet is False
    assert build().parse_args(["-q", *argv]).quiet is True
    assert build().parse_args([*argv, "-q"]).quiet is True
    assert build().parse_args(["--quiet", *argv, "--quiet"]).quiet is True


@pytest.mark.parametrize("build", [nbvh_parser, worker_parser, server_parser])
def test_version(build, capsys):
    with pytest.raises(SystemExit) as exit_:
        build().parse_args(["--version"])
    assert exit_.value.code == 0 and capsys.readouterr().out.split()[0] == build().prog
