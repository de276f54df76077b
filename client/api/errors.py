"""Errors from the service, with the details the server attaches (reason code, offending fields)."""

from __future__ import annotations

from dataclasses import dataclass, field

import grpc
from google.rpc import error_details_pb2
from grpc_status import rpc_status


@dataclass
class ApiError(Exception):
    status: str
    """gRPC status name: INVALID_ARGUMENT, NOT_FOUND, UNAUTHENTICATED, ..."""
    message: str
    reason: str = ""
    """The server's stable reason code (ErrorInfo.reason), e.g. "ASSET_UNSAFE_ARCHIVE"."""
    field_violations: list[tuple[str, str]] = field(default_factory=list)

    def __str__(self) -> str:
        where = "; ".join(f"{f}: {d}" for f, d in self.field_violations if d != self.message)
        return f"{self.status}{f' ({self.reason})' if self.reason else ''}: {self.message}" + (
            f" [{where}]" if where else ""
        )


def from_rpc_error(exc: grpc.RpcError) -> ApiError:
    code = exc.code() if hasattr(exc, "code") else grpc.StatusCode.UNKNOWN
    error = ApiError(code.name, exc.details() if hasattr(exc, "details") else str(exc))
    try:
        status = rpc_status.from_call(exc)
    except Exception:  # a status without rich details (e.g. from a proxy)
        status = None
    for detail in status.details if status else ():
        if detail.Is(error_details_pb2.ErrorInfo.DESCRIPTOR):
            info = error_details_pb2.ErrorInfo()
            detail.Unpack(info)
            error.reason = info.reason
        elif detail.Is(error_details_pb2.BadRequest.DESCRIPTOR):
            bad = error_details_pb2.BadRequest()
            detail.Unpack(bad)
            error.field_violations = [(v.field, v.description) for v in bad.field_violations]
    return error
