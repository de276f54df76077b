"""``nbvh-worker``'s entry point: the engine's command line, or a clear "install nbvh[engine]" where the engine's
dependencies are not installed (the base distribution is the SDK only; client/extras.py)."""

from __future__ import annotations

import sys
from collections.abc import Sequence

from nbvh.client.extras import launch


def main(argv: Sequence[str] | None = None) -> int:
    return launch("nbvh-worker", ("engine",), "nbvh.worker.cli", argv)


if __name__ == "__main__":
    sys.exit(main())
