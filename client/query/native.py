"""The C++ runtime (client/runtime) through its C API, via ctypes: the SDK's fast path.

The shared library is looked up in $NBVH_RUNTIME_LIB (a file), then beside this module (lib/libnbvh_runtime.so:
the wheel's copy, built by setup.py), then the repository's build folder (`scripts/build_runtime.sh` writes
build/runtime/libnbvh_runtime.so; an editable install has no copy of its own), then the system's library path.
:func:`library_path` says which one was loaded."""

from __future__ import annotations

import ctypes
import ctypes.util
import os
from collections.abc import Callable
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from nbvh.client.bundle import BundleError

_STATUS_CODES = {
    1: "not_a_bundle",
    2: "future_version",
    3: "unsupported",
    4: "corrupt",
    5: "truncated",
    6: "too_large",
    7: "unreadable",
}


class _OpenOptions(ctypes.Structure):
    _fields_ = [("threads", ctypes.c_uint32), ("flags", ctypes.c_uint32), ("max_bytes", ctypes.c_uint64)]


class _Hit(ctypes.Structure):
    _fields_ = [
        ("t", ctypes.c_float),
        ("normal", ctypes.c_float * 3),
        ("albedo", ctypes.c_float * 3),
        ("hit", ctypes.c_uint32),
    ]


HIT_DTYPE = np.dtype([("t", "<f4"), ("normal", "<f4", 3), ("albedo", "<f4", 3), ("hit", "<u4")])
assert HIT_DTYPE.itemsize == ctypes.sizeof(_Hit)
SCENE_HIT_DTYPE = np.dtype(
    [
        ("t", "<f4"),
        ("normal", "<f4", 3),
        ("albedo", "<f4", 3),
        ("hit", "<u4"),
        ("instance", "<u4"),
        ("prototype", "<u4"),
    ]
)
"""nbvh_scene_hit: a hit record plus the instance and prototype hit (UINT32_MAX on a miss)."""
NO_INSTANCE = 0xFFFFFFFF


class _SceneOptions(ctypes.Structure):
    _fields_ = [("bundle", _OpenOptions), ("max_manifest_bytes", ctypes.c_uint64)]


_F32P = ctypes.POINTER(ctypes.c_float)
_TRIANGLE_TRACER = ctypes.CFUNCTYPE(
    ctypes.c_int,
    ctypes.c_void_p,
    ctypes.c_uint32,
    _F32P,
    _F32P,
    _F32P,
    _F32P,
    ctypes.c_size_t,
    ctypes.c_int,
    ctypes.c_void_p,
)
"""nbvh_triangle_tracer (nbvh.h)."""


def _candidates() -> list[str]:
    found = []
    if os.environ.get("NBVH_RUNTIME_LIB"):
        found.append(os.environ["NBVH_RUNTIME_LIB"])
    packaged = Path(__file__).resolve().parent / "lib" / "libnbvh_runtime.so"
    found.append(str(packaged))
    repo_build = Path(__file__).resolve().parents[2] / "build" / "runtime" / "libnbvh_runtime.so"
    found.append(str(repo_build))
    system = ctypes.util.find_library("nbvh_runtime")
    if system:
        found.append(system)
    return found


@lru_cache(maxsize=1)
def load_library() -> ctypes.CDLL | None:
    """The runtime library, or None when it is not built."""
    for candidate in _candidates():
        if candidate and (os.path.isabs(candidate) is False or os.path.exists(candidate)):
            try:
                lib = ctypes.CDLL(candidate)
            except OSError:
                continue
            _declare(lib)
            return lib
    return None


def library_path() -> str | None:
    """The file (or, from the system's library path, the name) of the loaded runtime; None when there is none."""
    lib = load_library()
    return None if lib is None else lib._name


def _declare(lib: ctypes.CDLL) -> None:
    f32p = ctypes.POINTER(ctypes.c_float)
    lib.nbvh_open.argtypes = [ctypes.c_char_p, ctypes.POINTER(_OpenOptions), ctypes.POINTER(ctypes.c_void_p)]
    lib.nbvh_open.restype = ctypes.c_int
    lib.nbvh_close.argtypes = [ctypes.c_void_p]
    lib.nbvh_close.restype = None
    lib.nbvh_last_error_message.restype = ctypes.c_char_p
    lib.nbvh_closest_hit.argtypes = [
        ctypes.c_void_p,
        f32p,
        f32p,
        f32p,
        f32p,
        ctypes.POINTER(ctypes.c_int32),
        ctypes.c_size_t,
        ctypes.c_void_p,
    ]
    lib.nbvh_closest_hit.restype = ctypes.c_int
    lib.nbvh_occluded.argtypes = [
        ctypes.c_void_p,
        f32p,
        f32p,
        f32p,
        f32p,
        ctypes.POINTER(ctypes.c_int32),
        ctypes.c_size_t,
        ctypes.POINTER(ctypes.c_uint8),
    ]
    lib.nbvh_occluded.restype = ctypes.c_int
    lib.nbvh_segment_query.argtypes = [ctypes.c_void_p, f32p, f32p, ctypes.c_size_t, f32p, f32p, f32p, f32p]
    lib.nbvh_segment_query.restype = ctypes.c_int
    if not hasattr(lib, "nbvh_scene_open"):  # a library built before scene packages: bundles only
        return
    lib.nbvh_scene_open.argtypes = [ctypes.c_char_p, ctypes.POINTER(_SceneOptions), ctypes.POINTER(ctypes.c_void_p)]
    lib.nbvh_scene_open.restype = ctypes.c_int
    lib.nbvh_scene_close.argtypes = [ctypes.c_void_p]
    lib.nbvh_scene_close.restype = None
    lib.nbvh_scene_set_triangle_tracer.argtypes = [ctypes.c_void_p, _TRIANGLE_TRACER, ctypes.c_void_p]
    lib.nbvh_scene_set_triangle_tracer.restype = ctypes.c_int
    for name, out in (("nbvh_scene_closest_hit", ctypes.c_void_p), ("nbvh_scene_occluded", ctypes.c_void_p)):
        fn = getattr(lib, name)
        fn.argtypes = [ctypes.c_void_p, f32p, f32p, f32p, f32p, ctypes.c_size_t, out]
        fn.restype = ctypes.c_int


def available() -> bool:
    return load_library() is not None


def scene_available() -> bool:
    """Whether the loaded runtime has the scene-package API (nbvh_scene_open)."""
    lib = load_library()
    return lib is not None and hasattr(lib, "nbvh_scene_open")


def _f32(a: np.ndarray | None) -> np.ndarray | None:
    """float32 and contiguous (no copy when it already is); None stays None (the C API's "default")."""
    return None if a is None else np.ascontiguousarray(a, dtype=np.float32)


def _i32(a: np.ndarray | None) -> np.ndarray | None:
    return None if a is None else np.ascontiguousarray(a, dtype=np.int32)


def _ptr(a: np.ndarray | None, ctype=ctypes.c_float):
    return None if a is None else a.ctypes.data_as(ctypes.POINTER(ctype))


class NativeBundle:
    """An open bundle in the C++ runtime. Closed when garbage-collected or by :meth:`close`."""

    def __init__(self, path: str | os.PathLike, threads: int = 0) -> None:
        lib = load_library()
        if lib is None:
            raise RuntimeError("the C++ runtime is not built (scripts/build_runtime.sh)")
        self._lib = lib
        handle = ctypes.c_void_p()
        options = _OpenOptions(threads, 0, 0)
        status = lib.nbvh_open(os.fsencode(path), ctypes.byref(options), ctypes.byref(handle))
        if status != 0:
            message = (lib.nbvh_last_error_message() or b"").decode("utf-8", "replace")
            raise BundleError(_STATUS_CODES.get(status, "unreadable"), message or f"nbvh_open failed ({status})")
        self._handle: ctypes.c_void_p | None = handle  # None once closed

    def close(self) -> None:
        if getattr(self, "_handle", None):
            self._lib.nbvh_close(self._handle)
            self._handle = None

    def __del__(self) -> None:
        self.close()

    def _check(self, status: int) -> None:
        if status != 0:
            message = (self._lib.nbvh_last_error_message() or b"").decode("utf-8", "replace")
            raise ValueError(message or f"nbvh runtime call failed with status {status}")

    def closest_hit(self, o, d, tmin=None, tmax=None, lods=None) -> np.ndarray:
        """(N,) HIT_DTYPE records; tmin/tmax/lods None mean 0, +inf and the finest LoD for every ray."""
        o, d, tmin, tmax, lods = _f32(o), _f32(d), _f32(tmin), _f32(tmax), _i32(lods)
        assert o is not None and d is not None
        out = np.empty(len(o), HIT_DTYPE)  # the runtime writes every record, misses included
        self._check(
            self._lib.nbvh_closest_hit(
                self._handle,
                _ptr(o),
                _ptr(d),
                _ptr(tmin),
                _ptr(tmax),
                _ptr(lods, ctypes.c_int32),
                len(o),
                out.ctypes.data,
            )
        )
        return out

    def occluded(self, o, d, tmin=None, tmax=None, lods=None) -> np.ndarray:
        o, d, tmin, tmax, lods = _f32(o), _f32(d), _f32(tmin), _f32(tmax), _i32(lods)
        assert o is not None and d is not None
        out = np.zeros(len(o), np.uint8)
        self._check(
            self._lib.nbvh_occluded(
                self._handle,
                _ptr(o),
                _ptr(d),
                _ptr(tmin),
                _ptr(tmax),
                _ptr(lods, ctypes.c_int32),
                len(o),
                _ptr(out, ctypes.c_uint8),
            )
        )
        return out.astype(bool)

    def segment_query(self, entry, exit_) -> dict[str, np.ndarray]:
        entry, exit_ = _f32(entry), _f32(exit_)
        assert entry is not None and exit_ is not None
        n = len(entry)
        vis, depth = np.zeros(n, np.float32), np.zeros(n, np.float32)
        normal, albedo = np.zeros((n, 3), np.float32), np.zeros((n, 3), np.float32)
        self._check(
            self._lib.nbvh_segment_query(
                self._handle, _ptr(entry), _ptr(exit_), n, _ptr(vis), _ptr(depth), _ptr(normal), _ptr(albedo)
            )
        )
        return {"visibility": vis, "depth": depth, "normal": normal, "albedo": albedo}


TriangleCallback = Callable[[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray], object]
"""(prototype, origins, directions, tmin, tmax) in the prototype's frame -> an object with ``hit``, ``t``,
``normal`` and ``albedo`` arrays (a QueryResult)."""


class NativeScene:
    """An open scene package folder in the C++ runtime (nbvh_scene_open). Closed when garbage-collected or by
    :meth:`close`."""

    def __init__(self, folder: str | os.PathLike, threads: int = 0) -> None:
        lib = load_library()
        if lib is None or not hasattr(lib, "nbvh_scene_open"):
            raise RuntimeError("the C++ runtime with scene packages is not built (scripts/build_runtime.sh)")
        self._lib = lib
        handle = ctypes.c_void_p()
        options = _SceneOptions(_OpenOptions(threads, 0, 0), 0)
        status = lib.nbvh_scene_open(os.fsencode(folder), ctypes.byref(options), ctypes.byref(handle))
        if status != 0:
            message = (lib.nbvh_last_error_message() or b"").decode("utf-8", "replace")
            raise NativeSceneError(status, message or f"nbvh_scene_open failed ({status})")
        self._handle: ctypes.c_void_p | None = handle
        self._callback: Any = None  # the ctypes trampoline must live as long as the runtime may call it
        self._failure: BaseException | None = None

    def close(self) -> None:
        if getattr(self, "_handle", None):
            self._lib.nbvh_scene_close(self._handle)
            self._handle = None

    def __del__(self) -> None:
        self.close()

    def set_triangle_tracer(self, tracer: TriangleCallback | None) -> None:
        """Route the package's kept meshes to ``tracer`` (None removes it). An exception it raises fails the query
        and is raised again from it."""
        if tracer is None:
            self._callback = None
            self._check(self._lib.nbvh_scene_set_triangle_tracer(self._handle, _TRIANGLE_TRACER(), None))
            return

        def trampoline(_user, prototype, o, d, tmin, tmax, n, any_hit, out) -> int:
            try:
                shape = (int(n), 3)
                result = tracer(
                    int(prototype),
                    np.ctypeslib.as_array(o, shape).copy(),
                    np.ctypeslib.as_array(d, shape).copy(),
                    np.ctypeslib.as_array(tmin, (int(n),)).copy(),
                    np.ctypeslib.as_array(tmax, (int(n),)).copy(),
                )
                buffer = memoryview((ctypes.c_char * (int(n) * HIT_DTYPE.itemsize)).from_address(out)).cast("B")
                records = np.frombuffer(buffer, HIT_DTYPE)
                answer: Any = result
                hit = np.asarray(answer.hit, np.bool_)
                records["hit"] = hit
                records["t"] = np.where(hit, np.asarray(answer.t, np.float32), np.inf)
                records["normal"] = np.asarray(answer.normal, np.float32)
                records["albedo"] = np.asarray(answer.albedo, np.float32)
                return 0
            except BaseException as exc:  # carried across the C call and raised again there
                self._failure = exc
                return 10  # NBVH_ERROR_INTERNAL

        self._callback = _TRIANGLE_TRACER(trampoline)
        self._check(self._lib.nbvh_scene_set_triangle_tracer(self._handle, self._callback, None))

    def _check(self, status: int) -> None:
        failure, self._failure = self._failure, None
        if failure is not None:
            raise failure
        if status != 0:
            message = (self._lib.nbvh_last_error_message() or b"").decode("utf-8", "replace")
            raise ValueError(message or f"nbvh scene call failed with status {status}")

    def closest_hit(self, o, d, tmin=None, tmax=None) -> np.ndarray:
        """(N,) SCENE_HIT_DTYPE records, world frame; tmin/tmax None mean 0 and +inf."""
        o, d, tmin, tmax = _f32(o), _f32(d), _f32(tmin), _f32(tmax)
        assert o is not None and d is not None
        out = np.empty(len(o), SCENE_HIT_DTYPE)
        status = self._lib.nbvh_scene_closest_hit(
            self._handle, _ptr(o), _ptr(d), _ptr(tmin), _ptr(tmax), len(o), out.ctypes.data
        )
        self._check(status)
        return out

    def occluded(self, o, d, tmin=None, tmax=None) -> np.ndarray:
        o, d, tmin, tmax = _f32(o), _f32(d), _f32(tmin), _f32(tmax)
        assert o is not None and d is not None
        out = np.zeros(len(o), np.uint8)
        status = self._lib.nbvh_scene_occluded(
            self._handle, _ptr(o), _ptr(d), _ptr(tmin), _ptr(tmax), len(o), out.ctypes.data
        )
        self._check(status)
        return out.astype(bool)


class NativeSceneError(ValueError):
    """nbvh_scene_open refused a package: ``status`` is the nbvh_status, the message the runtime's."""

    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status
