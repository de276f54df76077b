"""Content checks of one asset file without importing it: is it what its extension says, and is it whole
(GLB chunk bounds, USDC table of contents, binary STL size, cut JSON, a .usdz's zip structure)."""

from __future__ import annotations

import json
import os
import re
import struct
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

from . import errors
from .archive import HEAD, READABLE_METHODS, member_chunks, scan_members, zip_from
from .culprit import Culprit
from .errors import PackageError
from .files import open_regular
from .formats import ASSET_EXTENSIONS, USD_LAYER_EXTENSIONS, extension
from .limits import PackageLimits
from .signatures import describe, looks_text, mismatch

_MAX_GLB_CHUNKS = 64  # glTF defines two chunk types; a GLB with more is walked no further
_MAX_JSON_SNIFF = 64 << 20  # a .gltf larger than this is only checked by its first bytes
_PLY_HEADER_MAX = 64 << 10  # a PLY header is a few hundred bytes; not finding its end in this much means garbage
_USDC_HEADER = 88  # USDC bootstrap: magic, version, table-of-contents offset, reserved words


@dataclass(frozen=True)
class _Probe:
    """One open file being sniffed: its first bytes, its size, and who to blame."""

    f: BinaryIO
    head: bytes
    size: int
    who: Culprit
    limits: PackageLimits

    def read_at(self, offset: int, n: int) -> bytes:
        self.f.seek(offset)
        return self.f.read(n)

    def error(self, code: str, message: str) -> PackageError:
        return self.who.error(code, message)


def sniff(path: Path, ext: str, who: Culprit, limits: PackageLimits) -> None:
    with open_regular(path, who) as f:
        size = os.fstat(f.fileno()).st_size
        if size == 0:
            raise who.error(errors.EMPTY, "the file is empty (0 bytes)")
        _SNIFFERS[ext](_Probe(f, f.read(HEAD), size, who, limits))


def _sniff_glb(p: _Probe) -> None:
    if not p.head.startswith(b"glTF"):
        raise mismatch(p.head, p.who, "a binary glTF (GLB) file")
    if p.size < 12:
        raise p.error(errors.TRUNCATED, f"truncated GLB: {p.size} bytes, shorter than the 12-byte GLB header")
    version, length = struct.unpack_from("<II", p.head, 4)
    if version != 2:
        raise p.error(errors.UNREADABLE, f"GLB container version {version}; only glTF 2.0 is supported")
    if length > p.size:
        raise p.error(errors.TRUNCATED, f"truncated GLB: the header declares {length} bytes but the file has {p.size}")
    if length < 20:
        raise p.error(errors.UNREADABLE, f"corrupt GLB: the header declares {length} bytes, too few for a JSON chunk")
    _walk_glb_chunks(p, length)


def _walk_glb_chunks(p: _Probe, length: int) -> None:
    offset, index = 12, 0
    while offset < length and index < _MAX_GLB_CHUNKS:
        if offset + 8 > length:
            raise p.error(
                errors.UNREADABLE,
                f"corrupt GLB: {length - offset} stray bytes at byte {offset}, too few for a chunk header",
            )
        chunk_len, chunk_type = struct.unpack("<II", p.read_at(offset, 8))
        if offset + 8 + chunk_len > length:
            raise p.error(
                errors.TRUNCATED,
                f"truncated GLB: chunk {index} at byte {offset} declares {chunk_len} "
                f"bytes, but only {length - offset - 8} remain",
            )
        if index == 0:
            _check_glb_json(p, chunk_type, p.read_at(offset + 8, chunk_len))
        offset, index = offset + 8 + chunk_len, index + 1


def _check_glb_json(p: _Probe, chunk_type: int, raw: bytes) -> None:
    if chunk_type != 0x4E4F534A:  # "JSON"
        raise p.error(errors.UNREADABLE, "corrupt GLB: the first chunk is not the JSON chunk")
    try:
        doc = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as exc:
        raise p.error(errors.UNREADABLE, f"corrupt GLB: the JSON chunk is not valid UTF-8 JSON ({exc})") from None
    _check_gltf_doc(p, doc)


def _check_gltf_doc(p: _Probe, doc: object) -> None:
    # glTF 2.0 requires the "asset" object; without it this is some other JSON under a glTF name.
    if not isinstance(doc, dict) or not isinstance(doc.get("asset"), dict):
        raise p.error(errors.NOT_AN_ASSET, 'valid JSON, but not a glTF document (no "asset" object)')


def _sniff_gltf(p: _Probe) -> None:
    if not p.head.lstrip(b"\xef\xbb\xbf \t\r\n").startswith(b"{"):
        raise mismatch(p.head, p.who, "a glTF JSON file")
    if p.size > _MAX_JSON_SNIFF:
        return
    raw = p.read_at(0, p.size)
    try:
        doc = json.loads(raw.decode("utf-8-sig"))
    except UnicodeDecodeError:
        raise p.error(errors.UNREADABLE, "a glTF file must be UTF-8 text") from None
    except json.JSONDecodeError as exc:
        # Cut JSON fails at its very end, or in a string that never closes (json reports where the string began).
        if exc.pos >= len(exc.doc.rstrip()) or exc.msg.startswith("Unterminated string"):
            raise p.error(
                errors.TRUNCATED, f"the JSON stops before the document ends ({exc.msg}); the file was probably cut off"
            ) from None
        raise p.error(errors.UNREADABLE, f"not valid JSON: {exc.msg} at line {exc.lineno} column {exc.colno}") from None
    _check_gltf_doc(p, doc)


def _sniff_obj(p: _Probe) -> None:
    if not looks_text(p.head):
        raise mismatch(p.head, p.who, "an OBJ file (a text format)")


def _sniff_ply(p: _Probe) -> None:
    if not re.match(rb"ply\r?\n", p.head):
        raise mismatch(p.head, p.who, "a PLY file")
    if b"end_header" not in p.read_at(0, _PLY_HEADER_MAX):
        if p.size <= _PLY_HEADER_MAX:
            raise p.error(errors.TRUNCATED, "the PLY header has no end_header line; the file was probably cut off")
        raise p.error(errors.UNREADABLE, f"no PLY end_header line in the first {_PLY_HEADER_MAX} bytes")


def _sniff_stl(p: _Probe) -> None:
    found = describe(p.head)
    if found and found[0] != "text" and not found[0].startswith("JSON"):  # an 80-byte binary STL header is free text
        raise mismatch(p.head, p.who, "an STL file")
    triangles = struct.unpack_from("<I", p.head, 80)[0] if p.size >= 84 else 0
    expected = 84 + 50 * triangles
    if p.size >= 84 and expected == p.size:
        return
    if p.head.lstrip().lower().startswith(b"solid") and looks_text(p.head):
        if b"endsolid" not in p.read_at(max(0, p.size - 1024), 1024).lower():
            raise p.error(
                errors.TRUNCATED, "ASCII STL without its closing endsolid line; the file was probably cut off"
            )
        return
    if looks_text(p.head):
        raise mismatch(p.head, p.who, "an STL file")
    if p.size < 84:
        raise p.error(errors.TRUNCATED, f"truncated STL: {p.size} bytes, shorter than the 84-byte binary STL header")
    if expected > p.size:
        raise p.error(
            errors.TRUNCATED,
            f"truncated binary STL: it declares {triangles} triangles ({expected} bytes) but the file has {p.size}",
        )


def _sniff_usda(p: _Probe) -> None:
    if not p.head.startswith(b"#usda"):
        raise mismatch(p.head, p.who, "a text USD (USDA) file, which starts with '#usda'")


def _sniff_usdc(p: _Probe) -> None:
    if not p.head.startswith(b"PXR-USDC"):
        raise mismatch(p.head, p.who, "a binary USD (USDC) file, which starts with 'PXR-USDC'")
    if p.size < _USDC_HEADER:
        raise p.error(errors.TRUNCATED, f"truncated USDC: {p.size} bytes, shorter than the {_USDC_HEADER}-byte header")
    toc = struct.unpack_from("<q", p.head, 16)[0]
    if toc >= p.size:
        raise p.error(
            errors.TRUNCATED, f"truncated USDC: its table of contents is at byte {toc} but the file has {p.size} bytes"
        )
    if toc < _USDC_HEADER:
        raise p.error(errors.UNREADABLE, f"corrupt USDC: its table of contents offset {toc} lies inside the header")


def _sniff_usd(p: _Probe) -> None:
    if p.head.startswith(b"PXR-USDC"):
        _sniff_usdc(p)
    elif p.head.startswith(b"#usda"):
        _sniff_usda(p)
    else:
        raise mismatch(p.head, p.who, "a USD file (USDA text or USDC binary)")


def _sniff_usdz(p: _Probe) -> None:
    with zip_from(p.f, p.head, p.size, p.who, "a USDZ package (a ZIP archive)") as zf:
        members = scan_members(zf, p.size, p.limits, p.who)
        for info, _ in members.files:
            if info.compress_type != zipfile.ZIP_STORED:
                raise p.who.error(
                    errors.UNREADABLE,
                    f"member {info.orig_filename!r} is compressed "
                    f"({READABLE_METHODS[info.compress_type]}); USD reads only uncompressed package "
                    "members",
                    where=info.orig_filename,
                )
        _check_usdz_layer(zf, zf.infolist()[0], p.who)


def _check_usdz_layer(zf: zipfile.ZipFile, first: zipfile.ZipInfo, who: Culprit) -> None:
    # The USDZ spec makes the first member the package's root layer; USD opens that one and nothing else first.
    name = first.orig_filename
    ext = extension(name)
    if first.is_dir() or ext not in USD_LAYER_EXTENSIONS:
        raise who.error(
            errors.NOT_AN_ASSET,
            f"a USDZ package must begin with its USD layer, but its first member is {name!r}",
            where=name,
        )
    chunks = member_chunks(zf, first, who.member(name))
    head = next(chunks, b"")[:8]
    chunks.close()
    ok = {"usdc": (b"PXR-USDC",), "usda": (b"#usda",), "usd": (b"PXR-USDC", b"#usda")}[ext]
    if not head.startswith(ok):
        raise who.error(
            errors.UNREADABLE, f"its root layer {name!r} is not a {ext.upper()} layer (it starts {head!r})", where=name
        )


_SNIFFERS: dict[str, Callable[[_Probe], None]] = {
    "glb": _sniff_glb,
    "gltf": _sniff_gltf,
    "obj": _sniff_obj,
    "ply": _sniff_ply,
    "stl": _sniff_stl,
    "usda": _sniff_usda,
    "usdc": _sniff_usdc,
    "usd": _sniff_usd,
    "usdz": _sniff_usdz,
}
assert set(_SNIFFERS) == ASSET_EXTENSIONS, "every importable format needs a sniffer"
