"""nbvh.client: the SDK. Bundle codec, Python ray-query runtime, the service's API client and the ``nbvh`` CLI.

``Client`` / ``AsyncClient`` (from ``nbvh.client.api``) are imported on first use, so reading bundles does not
pull in gRPC.
"""
from typing import Any

__all__ = ["ApiError", "AsyncClient", "Client", "ClientSettings"]


def __getattr__(name: str) -> Any:
    if name in __all__:
        from nbvh.client import api

        return getattr(api, name)
    raise AttributeError(f"module 'nbvh.client' has no attribute {name!r}")
