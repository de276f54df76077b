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
    retry_after_s: float | None = None
    """When the server said to try again (google.rpc.RetryInfo: a rate limit's refusal); None when it did not."""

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
        elif detail.Is(error_details_pb2.RetryInfo.DESCRIPTOR):
            retry = error_details_pb2.RetryInfo()
            detail.Unpack(retry)
            error.retry_after_s = retry.retry_delay.ToMilliseconds() / 1000.0
    return error


def submit_retry_delay(error: ApiError, attempt: int, max_wait_s: float) -> float | None:
    """How long to wait before sending a submission again after ``error`` on attempt ``attempt`` (0, 1, ...), or
    None when it must not be retried: a lost connection (UNAVAILABLE) backs off exponentially; a rate limit
    (RESOURCE_EXHAUSTED with a RetryInfo) is waited out as the server says, unless that is over ``max_wait_s``.
    RESOURCE_EXHAUSTED without one (too many active jobs, a message too large) is not retried."""
    if error.status == "UNAVAILABLE":
        return min(5.0, 0.5 * 2**attempt)
    if error.status == "RESOURCE_EXHAUSTED" and error.retry_after_s is not None and error.retry_after_s <= max_wait_s:
        return error.retry_after_s
    return None
