"""Refuse a flattened scene the process cannot hold before allocating it, with the figures, rather than failing
somewhere inside the flattening (or swapping for minutes without a limit): a few kB of nested PointInstancers can
place tens of millions of triangles, all within the geometry limits."""

from __future__ import annotations

import resource

FLATTEN_OVERHEAD = 1.35
"""Peak memory of flattening over the size of its output arrays: the chunked float64 temporaries and the
geometry check's mask. Measured 1.27 on 40.5M instanced triangles (3.3 GB peak for 2.6 GB of arrays)."""


class SceneMemoryError(MemoryError):
    """The flattened scene needs more memory than the process may allocate; the message gives both figures."""

    refused_before_allocating = True
    """Tells the job sandbox (:func:`nbvh.worker.jobs.sandbox.limit_of_exception`) to show this message."""


def flattened_bytes(vertices: int, triangles: int, *, uvs: bool, colors: bool) -> int:
    """Bytes of the arrays :func:`~nbvh.worker.assets.finalize.assemble` allocates: float32 positions and
    normals (and UVs, colours), int32 corner indices and material ids."""
    per_vertex = 24 + (8 if uvs else 0) + (12 if colors else 0)
    return vertices * per_vertex + triangles * 16


def data_limit_left() -> int | None:
    """Bytes the process may still allocate under its ``RLIMIT_DATA`` (the job sandbox's memory limit), or
    None when it has none."""
    soft, _hard = resource.getrlimit(resource.RLIMIT_DATA)
    if soft == resource.RLIM_INFINITY:
        return None
    return max(0, soft - _vm_data())


def _vm_data() -> int:
    """The process's current data segment (what RLIMIT_DATA counts), from /proc; 0 where there is no /proc."""
    try:
        with open("/proc/self/status", encoding="ascii") as status:
            for line in status:
                if line.startswith("VmData:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


def check_flatten_memory(vertices: int, triangles: int, *, uvs: bool, colors: bool, source: str) -> None:
    """Raise :class:`SceneMemoryError` when flattening ``triangles`` / ``vertices`` would not fit the memory the
    process has left."""
    left = data_limit_left()
    if left is None:
        return
    need = int(flattened_bytes(vertices, triangles, uvs=uvs, colors=colors) * FLATTEN_OVERHEAD)
    if need > left:
        raise SceneMemoryError(
            f"{source}: the flattened scene has {triangles:,} triangles and {vertices:,} vertices; flattening it "
            f"needs about {need >> 20:,} MiB, more than the {left >> 20:,} MiB this job has left"
        )
