"""A worker's unpacking bounds (``PackageLimits``) as a task carries them (``UnpackLimits`` in worker.proto)."""

from __future__ import annotations

import dataclasses
from typing import Any

from nbvh.proto.worker import UnpackLimits
from nbvh.worker.intake import PackageLimits


def limits_message(limits: PackageLimits) -> UnpackLimits:
    """Every field, by name: a field PackageLimits gains without one in UnpackLimits fails here, loudly."""
    return UnpackLimits(**dataclasses.asdict(limits))


def limits_fields(message: UnpackLimits) -> dict[str, Any]:
    """The ``PackageLimits`` keyword arguments a task sets; fields it leaves at zero keep the worker's default
    (proto3 cannot tell zero from unset, and no limit is meaningful at zero)."""
    return {f.name: getattr(message, f.name) for f in dataclasses.fields(PackageLimits) if getattr(message, f.name, 0)}
