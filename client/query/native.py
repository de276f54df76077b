"""The C++ runtime (client/runtime) through its C API, via ctypes: the SDK's fast path.

The shared library is looked up in $NBVH_RUNTIME_LIB (a file), then beside this module (lib/libnbvh_runtime.so:
the wheel's copy, built by setup.py), then the repository's build folder (`scripts/build_runtime.sh` writes
build/runtime/libnbvh_runtime.so; an editable install has no copy of its own), then the system's library path.
:func:`library_path` says which one was loaded."""

from __future__ import annotations

import ctypes
import ctypes.util
import os
from functools import lru_cache
from pathlib import Path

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


def available() -> bool:
    return load_library() is not None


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
