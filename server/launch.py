"""``nbvh-server``'s entry point: the service's command line, or a clear "install nbvh[server]" where the
service's dependencies (the engine among them, for the embedded worker) are not installed (client/extras.py)."""

from __future__ import annotations

import sys
from collections.abc import Sequence

from nbvh.client.extras import launch


def main(argv: Sequence[str] | None = None) -> int:
    return launch("nbvh-server", ("server",), "nbvh.server.cli", argv)


if __name__ == "__main__":
    sys.exit(main())
