"""nbvh.client: the SDK. ``bundle`` (the .nbvh codec), ``query`` (the Python ray-query runtime, native or
onnxruntime), ``api`` (the service's client), ``cli`` / ``jobs_cli`` (``nbvh``), ``command_line`` and
``spec_flags`` (flags shared by all three command lines); ``runtime/`` is the C++ SDK, ``native/`` the C++
shared by it and the engine's extensions.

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
