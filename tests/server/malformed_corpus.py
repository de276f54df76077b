"""A corpus of malformed uploads for the service tests, every file generated here (no fixtures on disk).

Zips are built with :mod:`zipfile` (crafted ``ZipInfo`` entries for links) and patched byte by byte with
:mod:`struct` where zipfile refuses to write the lie (the builders of ``tests.support.archives``); GLBs come from
trimesh and are cut short; the glTF and USDA files referencing things outside their folder are written as text.

Each :class:`Case` says what the server must answer, so the test module only has to submit and compare.
"""

from __future__ import annotations

import gzip
import json
import stat
import struct
import zipfile
import zlib
from collections.abc import Callable
from dataclasses import dataclass

import trimesh

from tests.support.archives import Member, member, patch_member, with_uncompressed_size, zip_bytes

# Limits of the server the corpus is sent to (see test_malformed_uploads.corpus_config).
MAX_UPLOAD = 512 << 10
MAX_UNPACKED = 64 << 20
MAX_FILES = 64


# --- builders ---------------------------------------------------------------------------------------------------


def glb_bytes(seed: int = 0) -> bytes:
    """A valid little GLB (one box); ``seed`` changes its extents, so different seeds give different bytes."""
    return trimesh.creation.box(extents=(1.0 + 0.01 * seed, 0.5, 0.7)).export(file_type="glb")


def png_bytes(width: int = 4, height: int = 4) -> bytes:
    """A valid grey RGB PNG, written by hand (signature, IHDR, IDAT, IEND)."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    rows = b"".join(b"\x00" + b"\x80" * (3 * width) for _ in range(height))
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0))
        + chunk(b"IDAT", zlib.compress(rows))
        + chunk(b"IEND", b"")
    )


def gltf_with_buffer_uri(uri: str) -> tuple[bytes, dict[str, bytes]]:
    """A box as .gltf JSON whose first buffer is ``uri``; the second buffer's file comes along (name -> bytes)."""
    files = trimesh.creation.box().export(file_type="gltf")
    doc = json.loads(files["model.gltf"])
    assert [b["uri"] for b in doc["buffers"]] == ["gltf_buffer_0.bin", "gltf_buffer_1.bin"], doc["buffers"]
    doc["buffers"][0]["uri"] = uri
    return json.dumps(doc).encode(), {"gltf_buffer_1.bin": files["gltf_buffer_1.bin"]}


QUAD = (
    '    def Mesh "Quad"\n    {\n        int[] faceVertexCounts = [4]\n'
    "        int[] faceVertexIndices = [0, 1, 2, 3]\n"
    "        point3f[] points = [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)]\n    }\n"
)


def usda_referencing(asset_path: str, own_mesh: bool = True) -> bytes:
    """A USDA layer (with one mesh of its own unless ``own_mesh`` is False) and a prim that references the layer
    at ``asset_path``."""
    return (
        '#usda 1.0\n(\n    defaultPrim = "Root"\n)\n\ndef Xform "Root"\n{\n'
        + (QUAD if own_mesh else "")
        + f'    def "Other" (\n        references = @{asset_path}@\n    )\n    {{\n    }}\n}}\n'
    ).encode()


# --- the corpus -------------------------------------------------------------------------------------------------

PLAIN = ("grpc", "rest-raw", "rest-multipart")
"""Client.submit over gRPC; REST with the raw body (Content-Length announces the size); REST multipart."""


@dataclass(frozen=True)
class Case:
    id: str
    filename: str
    build: Callable[[], bytes]
    reason: str
    """INVALID_ARGUMENT reason (ErrorInfo.reason / problem+json "code"), or for ``accepted`` cases the final
    job's error.code."""
    needles: tuple[str, ...]
    """Substrings the message must contain: the member, reference or number at fault."""
    root_file: str = ""
    field: str = "asset"
    """The field violation (gRPC BadRequest / problem+json invalid_params) a rejection names."""
    surfaces: tuple[str, ...] = PLAIN
    accepted: bool = False
    """Passes every check made before the job is acknowledged; the worker finds the problem and fails the job."""
    unpacks: bool = False
    """(accepted cases) The upload unpacks fine and the import rejects it, so the job folder holds a copy."""
    shares_good_blob: bool = False
    """The bytes are the good job's upload: rejecting them must keep that blob."""
    known_bug: str = ""
    """Reason for an xfail(strict=True): the answer is clear but not the documented one."""


def _model() -> bytes:
    return glb_bytes(1)


def _zip_with(extra: Member, compression: int = zipfile.ZIP_DEFLATED) -> bytes:
    return zip_bytes([("model.glb", _model()), extra], compression)


def _truncated_glb() -> bytes:
    good = glb_bytes(2)
    return good[: len(good) * 6 // 10]


def _bomb_by_ratio() -> bytes:
    return _zip_with(("pad.bin", bytes(16 << 20)))  # 16 MiB of zeros in ~16 KB


def _bomb_overall() -> bytes:
    # Each member is under the 1 MiB ratio grace; together 4 MiB of zeros from a few KB.
    return zip_bytes([("model.glb", _model())] + [(f"pad/{i}.bin", bytes(512 << 10)) for i in range(8)])


def _bomb_overlap() -> bytes:
    data = zip_bytes([("model.glb", _model()), ("copy.glb", b"x" * 100)])
    return patch_member(data, 1, central=(42, "<I"), value=0)  # the second entry points at the first's data


def _bomb_lying_header() -> bytes:
    # 3 MiB of zeros whose headers both claim 1000 bytes: every header check passes, extraction counts the truth.
    return with_uncompressed_size(_zip_with(("pad.bin", bytes(3 << 20))), 1, 1000)


def _declared_too_large() -> bytes:
    return with_uncompressed_size(_zip_with(("big.bin", b"\x01" * 5000), zipfile.ZIP_STORED), 1, 100 << 20)


def _encrypted() -> bytes:
    return patch_member(_zip_with(("secret.bin", b"payload")), 1, local=(6, "<H"), central=(8, "<H"), value=0x1)


def _deflate64() -> bytes:
    return patch_member(_zip_with(("buf.bin", b"data" * 10)), 1, local=(8, "<H"), central=(10, "<H"), value=9)


def _truncated_zip() -> bytes:
    data = _zip_with(("buf.bin", bytes(range(256)) * 16))
    return data[: len(data) // 2]


def _gltf_zip(uri: str) -> bytes:
    doc, extra = gltf_with_buffer_uri(uri)
    return zip_bytes([("scene.gltf", doc), *list(extra.items())])  # at the top, so ../ leaves the unpack folder


def _gltf_single(uri: str) -> bytes:
    return gltf_with_buffer_uri(uri)[0]


CASES: tuple[Case, ...] = (
    # --- single files ---
    Case("truncated-glb", "cut.glb", _truncated_glb, "ASSET_TRUNCATED", ("truncated GLB", "the header declares")),
    Case("png-named-glb", "photo.glb", png_bytes, "ASSET_NOT_AN_ASSET", ("PNG image", "GLB")),
    Case(
        "text-named-glb",
        "notes.glb",
        lambda: b"hello, this is not a mesh\n",
        "ASSET_NOT_AN_ASSET",
        ("the content is text",),
    ),
    Case(
        "gzip-named-obj",
        "mesh.obj",
        lambda: gzip.compress(b"v 0 0 0\n" * 64, mtime=0),
        "ASSET_NOT_AN_ASSET",
        ("gzip archive", "OBJ"),
    ),
    Case(
        "exe",
        "setup.exe",
        lambda: b"\x7fELF\x02\x01\x01" + bytes(57),
        "ASSET_UNSUPPORTED_FORMAT",
        ("the extension .exe", ".glb", ".zip"),
    ),
    Case("txt", "readme.txt", lambda: b"just some notes\n", "ASSET_UNSUPPORTED_FORMAT", ("the extension .txt",)),
    Case("no-extension", "model", lambda: b"v 0 0 0\n", "ASSET_UNSUPPORTED_FORMAT", ("without an extension",)),
    Case("empty-file", "empty.glb", lambda: b"", "ASSET_EMPTY", ("empty.glb", "empty")),
    Case(
        "root-file-for-single-file",
        "single.glb",
        lambda: glb_bytes(3),
        "ASSET_ROOT_FILE_MISSING",
        ("'other.glb'", "not a .zip"),
        root_file="other.glb",
    ),
    Case(
        "at-the-size-limit",
        "exact.glb",
        lambda: b"\x00\x01" * (MAX_UPLOAD // 2),
        "ASSET_UNREADABLE",
        ("unrecognised content",),
    ),
    Case(
        "usdz-slip",
        "scene.usdz",
        lambda: zip_bytes(
            [("scene.usda", usda_referencing("./none.usda")), ("../evil.png", b"owned")], zipfile.ZIP_STORED
        ),
        "ASSET_UNSAFE_ARCHIVE",
        ("'../evil.png'", "'..' component"),
    ),
    # --- archives: names, links, counts ---
    Case(
        "zip-slip",
        "slip.zip",
        lambda: _zip_with(("../evil.glb", b"owned")),
        "ASSET_UNSAFE_ARCHIVE",
        ("'../evil.glb'", "'..' component"),
    ),
    Case(
        "zip-slip-backslash",
        "slip2.zip",
        lambda: _zip_with(("..\\..\\evil.glb", b"owned")),
        "ASSET_UNSAFE_ARCHIVE",
        ("evil.glb", "'..' component"),
    ),
    Case(
        "zip-absolute-member",
        "abs.zip",
        lambda: _zip_with(("/etc/cron.d/evil.glb", b"owned")),
        "ASSET_UNSAFE_ARCHIVE",
        ("'/etc/cron.d/evil.glb'", "absolute path"),
    ),
    Case(
        "zip-drive-letter",
        "drive.zip",
        lambda: _zip_with(("C:\\Windows\\evil.glb", b"owned")),
        "ASSET_UNSAFE_ARCHIVE",
        ("evil.glb", "drive letter"),
    ),
    Case(
        "zip-symlink",
        "link.zip",
        lambda: _zip_with(member("textures/albedo.png", stat.S_IFLNK | 0o777, b"/etc/shadow")),
        "ASSET_UNSAFE_ARCHIVE",
        ("'textures/albedo.png'", "symbolic link"),
    ),
    Case(
        "zip-fifo",
        "fifo.zip",
        lambda: _zip_with(member("pipe", stat.S_IFIFO | 0o644)),
        "ASSET_UNSAFE_ARCHIVE",
        ("'pipe'", "FIFO"),
    ),
    Case(
        "zip-too-many-files",
        "many.zip",
        lambda: zip_bytes([("model.glb", _model())] + [(f"tex/{i}.png", b"x") for i in range(MAX_FILES)]),
        "ASSET_TOO_MANY_FILES",
        (f"{MAX_FILES + 1} members", f"limit of {MAX_FILES}"),
    ),
    Case(
        "zip-path-too-deep",
        "deep.zip",
        lambda: zip_bytes([("/".join(["d"] * 40) + "/model.glb", _model())]),
        "ASSET_PATH_TOO_LONG",
        ("41 levels deep",),
    ),
    Case("zip-encrypted", "secret.zip", _encrypted, "ASSET_ENCRYPTED", ("'secret.bin'", "encrypted")),
    Case("zip-deflate64", "d64.zip", _deflate64, "ASSET_UNSUPPORTED_FORMAT", ("'buf.bin'", "compression method 9")),
    Case("zip-truncated", "cut.zip", _truncated_zip, "ASSET_TRUNCATED", ("end-of-archive record",)),
    Case("zip-that-is-a-png", "photo.zip", png_bytes, "ASSET_NOT_AN_ASSET", ("PNG image", "ZIP archive")),
    Case("zip-only-folders", "folders.zip", lambda: zip_bytes([("only/a/folder/", b"")]), "ASSET_EMPTY", ("no files",)),
    # --- archives: bombs ---
    Case(
        "zip-bomb-ratio",
        "bomb.zip",
        _bomb_by_ratio,
        "ASSET_ARCHIVE_BOMB",
        ("'pad.bin'", "compression ratio", "limit of 200"),
    ),
    Case(
        "zip-bomb-overall-ratio",
        "bomb2.zip",
        _bomb_overall,
        "ASSET_ARCHIVE_BOMB",
        ("the archive declares", "compression ratio"),
    ),
    Case(
        "zip-bomb-overlapping",
        "overlap.zip",
        _bomb_overlap,
        "ASSET_ARCHIVE_BOMB",
        ("'model.glb'", "'copy.glb'", "overlap"),
    ),
    Case(
        "zip-declared-too-large",
        "huge.zip",
        _declared_too_large,
        "ASSET_TOO_LARGE",
        ("'big.bin'", f"declares {100 << 20} bytes", f"limit of {MAX_UNPACKED} bytes"),
    ),
    # --- archives: the root file ---
    Case(
        "zip-two-assets-no-root-file",
        "pair.zip",
        lambda: zip_bytes([("car.glb", glb_bytes(4)), ("wheel.glb", glb_bytes(5))]),
        "ASSET_ROOT_FILE_AMBIGUOUS",
        ("2 asset files", "'car.glb'", "'wheel.glb'", "root_file"),
    ),
    Case(
        "zip-root-file-missing",
        "kit.zip",
        lambda: zip_bytes([("models/Car.glb", glb_bytes(6))]),
        "ASSET_ROOT_FILE_MISSING",
        ("'models/car.glb'", "did you mean 'models/Car.glb'"),
        root_file="models/car.glb",
    ),
    Case(
        "zip-root-file-escapes",
        "kit2.zip",
        lambda: zip_bytes([("models/Car.glb", glb_bytes(7))]),
        "ASSET_ROOT_FILE_MISSING",
        ("'../Car.glb'", "'..'"),
        root_file="../Car.glb",
    ),
    Case(
        "zip-root-file-not-an-asset",
        "kit3.zip",
        lambda: _zip_with(("tex.png", png_bytes())),
        "ASSET_NOT_AN_ASSET",
        ("'tex.png'", "not an asset file"),
        root_file="tex.png",
    ),
    Case(
        "zip-without-asset",
        "docs.zip",
        lambda: zip_bytes([("readme.txt", b"hi"), ("tex.png", png_bytes())]),
        "ASSET_NOT_AN_ASSET",
        ("no asset file", "'readme.txt'", "'tex.png'"),
    ),
    # --- the upload's own name and size ---
    Case(
        "filename-parent",
        "../../etc/evil.glb",
        lambda: glb_bytes(8),
        "BAD_FILENAME",
        ("plain file name",),
        field="header.filename",
        surfaces=("grpc-raw", "rest-raw", "rest-multipart"),
    ),
    Case(
        "filename-absolute",
        "/tmp/evil.glb",
        lambda: glb_bytes(9),
        "BAD_FILENAME",
        ("plain file name",),
        field="header.filename",
        surfaces=("grpc-raw", "rest-raw", "rest-multipart"),
    ),
    Case(
        "oversized-announced",
        "big.glb",
        lambda: b"\x00" * (MAX_UPLOAD + 1),
        "UPLOAD_TOO_LARGE",
        (f"upload of {MAX_UPLOAD + 1} bytes", f"limit of {MAX_UPLOAD} bytes"),
        field="header.size",
        surfaces=("grpc", "rest-raw"),
    ),
    Case(
        "oversized-unannounced",
        "big2.glb",
        lambda: b"\x01" * (2 * MAX_UPLOAD),
        "UPLOAD_TOO_LARGE",
        (f"exceeds this server's limit of {MAX_UPLOAD} bytes",),
        surfaces=("grpc-unannounced", "rest-chunked", "rest-multipart"),
    ),
    Case(
        "header-size-too-small",
        "short.glb",
        lambda: glb_bytes(10),
        "SIZE_MISMATCH",
        ("larger than the", "bytes its header announced"),
        field="header.size",
        surfaces=("grpc-size-minus",),
    ),
    Case(
        "header-size-too-large",
        "long.glb",
        lambda: glb_bytes(11),
        "SIZE_MISMATCH",
        ("upload ended after", "bytes its header announced"),
        field="header.size",
        surfaces=("grpc-size-plus",),
    ),
    Case(
        "checksum-mismatch",
        "sum.glb",
        lambda: glb_bytes(12),
        "CHECKSUM_MISMATCH",
        ("not the", "announced"),
        field="header.sha256",
        surfaces=("grpc-bad-sha", "rest-bad-sha"),
    ),
    Case("interrupted-upload", "cut-off.glb", lambda: glb_bytes(13), "", (), surfaces=("rest-interrupted",)),
    # --- accepted, then failed by the worker ---
    Case(
        "zip-bomb-lying-header",
        "liar.zip",
        _bomb_lying_header,
        "ASSET_ARCHIVE_BOMB",
        ("'pad.bin'", "past the 1000 bytes its header declares"),
        accepted=True,
        surfaces=("grpc", "rest-multipart"),
    ),
    Case(
        "zip-root-content-mismatch",
        "masked.zip",
        lambda: zip_bytes([("model.glb", png_bytes())]),
        "ASSET_NOT_AN_ASSET",
        ("'model.glb'", "PNG image"),
        accepted=True,
        surfaces=("grpc",),
    ),
    Case(
        "gltf-parent-reference",
        "parent.zip",
        lambda: _gltf_zip("../outside.bin"),
        "ASSET_OUTSIDE_REFERENCE",
        ("'../outside.bin'", "outside the asset root"),
        accepted=True,
        unpacks=True,
        surfaces=("grpc", "rest-raw"),
    ),
    Case(
        "gltf-absolute-reference",
        "abs.gltf",
        lambda: _gltf_single("/etc/hosts"),
        "ASSET_OUTSIDE_REFERENCE",
        ("'/etc/hosts'", "outside the asset root"),
        accepted=True,
        unpacks=True,
        surfaces=("grpc",),
    ),
    Case(
        "gltf-file-uri",
        "uri.gltf",
        lambda: _gltf_single("file:///etc/passwd"),
        "ASSET_NOT_FOUND",
        ("'file:///etc/passwd'", "not found"),
        accepted=True,
        unpacks=True,
        surfaces=("grpc",),
    ),
    Case(
        "usda-parent-reference",
        "parent.usda",
        lambda: usda_referencing("../other.usda"),
        "ASSET_OUTSIDE_REFERENCE",
        ("other.usda", "USD layer", "outside the asset root"),
        accepted=True,
        unpacks=True,
        surfaces=("grpc",),
    ),
    Case(
        "usda-absolute-reference",
        "abs.usda",
        lambda: usda_referencing("/etc/hosts"),
        "ASSET_OUTSIDE_REFERENCE",
        ("'/etc/hosts'", "USD layer", "outside the asset root"),
        accepted=True,
        unpacks=True,
        surfaces=("grpc",),
    ),
    Case(
        "usda-missing-layer",
        "dangling.usda",
        lambda: usda_referencing("missing.usda", own_mesh=False),
        "ASSET_EMPTY",
        ("no triangles",),
        accepted=True,
        unpacks=True,
        surfaces=("grpc",),
    ),
)

GOOD_BYTES_CASE_ID = "good-bytes-with-root-file"
"""One more case, built by the test module from the good job's own upload (which this module does not know)."""
