"""Safe intake of an uploaded asset: one asset file, or a .zip of a folder plus the name of its root asset file.

The compression server calls this before it acknowledges a job. Uploads are untrusted, so everything that can be
hostile or broken about the *container* is decided here, each with its own :class:`PackageError` code and a
message naming the offending member: archive members escaping the unpack folder, symlinks and device files, zip
bombs (declared sizes, compression ratios, overlapping members, and headers that lie, caught by counting the bytes
actually written), encrypted members, ambiguous or missing root files, and content that does not match its
extension (:func:`sniff_asset`). What the asset *references* is checked later by
:func:`~nbvh.worker.assets.load_asset`, confined to :attr:`UnpackedAsset.root`.

    >>> asset = unpack_upload(Path("upload.bin"), "car.zip", Path("jobs/42/asset"), root_file="car/car.gltf")
    >>> load_asset(asset.entry, asset_root=asset.root)

Zip reading is Python's :mod:`zipfile`; nothing here parses the zip format by hand. The rules are listed in
``docs/uploads.md``.
"""

from __future__ import annotations

import os
import shutil
import stat
import tempfile
from dataclasses import dataclass
from pathlib import Path

from . import errors
from .archive import NAME_MAX, choose_entry, extract, open_zip, scan_members
from .culprit import Culprit
from .files import place_file
from .formats import ARCHIVE_EXTENSION, ASSET_EXTENSIONS, asset_types, extension, extension_text
from .limits import PackageLimits
from .sniff import sniff


@dataclass(frozen=True)
class UnpackedAsset:
    """An accepted upload, laid out on disk."""

    root: Path
    """The directory every reference must stay inside (pass as ``asset_root`` to ``load_asset``)."""
    entry: Path
    """The asset file to import."""
    files: int
    """Regular files placed under ``root``."""
    unpacked_bytes: int
    """Bytes of those files."""


def inspect_upload(path: Path, filename: str, root_file: str = "", limits: PackageLimits = PackageLimits()) -> None:
    """Cheap validation only (no extraction): raise :class:`PackageError` for what :func:`unpack_upload` would
    reject before writing a byte.

    ``path`` is the upload as the server stored it (its own name does not matter); ``filename`` is the name the
    client gave it, whose extension says what it is. A single asset file is sniffed (:func:`sniff_asset`); a .zip
    has its member list checked and its root file chosen, but member contents are only read by
    :func:`unpack_upload`, which also sniffs the root file once it is on disk.
    """
    who = Culprit.upload(filename)
    ext = _upload_kind(filename, who)
    size = _check_upload_file(Path(path), who, limits)
    if ext == ARCHIVE_EXTENSION:
        with open_zip(Path(path), who) as zf:
            choose_entry(scan_members(zf, size, limits, who), root_file, who)
    else:
        _check_single_root_file(filename, root_file, who)
        sniff(Path(path), ext, who, limits)


def unpack_upload(
    path: Path, filename: str, dest: Path, root_file: str = "", limits: PackageLimits = PackageLimits()
) -> UnpackedAsset:
    """Validate the upload and lay it out in ``dest`` (which must be an empty folder or not exist).

    A single asset file becomes ``dest/<sanitised filename>``, hard-linked to ``path`` when both are on one
    filesystem and the upload is already 0o644, else copied. A .zip is extracted member by member,
    counting the bytes written. Everything is built in a temporary folder next to ``dest`` and renamed into place,
    so a rejected or failed upload leaves nothing behind. Symlinks are never followed or created; files are
    created 0o644, folders 0o755. Raises :class:`PackageError`, or ``FileExistsError`` when ``dest`` is taken.
    """
    who = Culprit.upload(filename)
    dest = Path(os.path.abspath(os.fspath(dest)))
    _check_dest(dest)
    ext = _upload_kind(filename, who)
    size = _check_upload_file(Path(path), who, limits)
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{dest.name}.", suffix=".partial", dir=dest.parent))
    try:
        if ext == ARCHIVE_EXTENSION:
            entry, files, written = _unpack_zip(Path(path), size, tmp, root_file, limits, who)
        else:
            _check_single_root_file(filename, root_file, who)
            sniff(Path(path), ext, who, limits)
            entry, files = (sanitise_filename(filename),), 1
            written = place_file(Path(path), tmp / entry[0], who)
        os.chmod(tmp, 0o755)  # mkdtemp makes it private; the worker may run as another user
        _publish(tmp, dest)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)  # fd-based on Linux: never follows a symlink out of tmp
        raise
    return UnpackedAsset(root=dest, entry=dest.joinpath(*entry), files=files, unpacked_bytes=written)


def sniff_asset(path: Path, *, limits: PackageLimits = PackageLimits()) -> None:
    """Content checks of one asset file without importing it; raise :class:`PackageError`.

    Rejects an empty file (``empty``); an unknown extension (``unsupported_format``); content that is recognisably
    something else, such as a PNG or plain text named .glb (``not_an_asset``); content of another asset type, or
    garbage (``unreadable``); a file cut short (``truncated``): GLB length and chunk bounds, USDC
    table-of-contents offset, binary STL triangle count, a .gltf whose JSON stops early, a .usdz without its
    end-of-archive record. A .usdz is checked as a package (valid zip, safe member names, no links, uncompressed
    members, sane sizes, a USD layer first) but not unpacked.
    """
    path = Path(path)
    who = Culprit.upload(path.name)
    ext = extension(path.name)
    if ext not in ASSET_EXTENSIONS:
        raise who.error(
            errors.UNSUPPORTED_FORMAT, f"{extension_text(ext)} is not an asset type; supported: {asset_types()}"
        )
    sniff(path, ext, who, limits)


def sanitise_filename(filename: str) -> str:
    """The client's file name reduced to one safe path component: folders (``/`` or ``\\``; browsers on Windows
    send ``C:\\fakepath\\x.glb``), unprintable characters and leading dots dropped, at most 255 bytes."""
    base = filename.replace("\\", "/").rsplit("/", 1)[-1]
    base = "".join(c for c in base if c.isprintable()).strip()
    ext_len = len(extension(base))
    stem = base[: -ext_len - 1] if ext_len else base
    suffix = base[len(stem) :]  # the extension as sent, case kept
    stem = stem.lstrip(".").strip() or "asset"  # a leading dot would hide the file
    while len((stem + suffix).encode("utf-8")) > NAME_MAX and len(stem) > 1:
        stem = stem[:-1]
    return stem + suffix


def _check_upload_file(path: Path, who: Culprit, limits: PackageLimits) -> int:
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        raise who.error(errors.NOT_FOUND, "the uploaded file is missing on the server") from None
    if not stat.S_ISREG(st.st_mode):  # lstat: a symlink is refused, never followed
        raise who.error(errors.UNREADABLE, "the upload is not a regular file")
    if st.st_size == 0:
        raise who.error(errors.EMPTY, "the upload is empty (0 bytes)")
    if st.st_size > limits.max_upload_bytes:
        raise who.error(
            errors.TOO_LARGE, f"the upload is {st.st_size} bytes, over the limit of {limits.max_upload_bytes} bytes"
        )
    return st.st_size


def _upload_kind(filename: str, who: Culprit) -> str:
    ext = extension(filename)
    if ext != ARCHIVE_EXTENSION and ext not in ASSET_EXTENSIONS:
        raise who.error(
            errors.UNSUPPORTED_FORMAT,
            f"{extension_text(ext)} is not an upload type; supported: {asset_types()}, or .zip of a folder",
        )
    return ext


def _check_single_root_file(filename: str, root_file: str, who: Culprit) -> None:
    # A root file only means something inside a .zip; silently ignoring one would hide a client bug.
    if root_file and root_file not in (filename, sanitise_filename(filename)):
        raise who.error(
            errors.ROOT_FILE_MISSING,
            f"root_file {root_file!r} was given, but the upload is a single asset file, not a .zip",
            where=root_file,
        )


def _check_dest(dest: Path) -> None:
    if os.path.islink(dest):
        raise FileExistsError(f"unpack destination {str(dest)!r} is a symbolic link")
    if dest.exists() and (not dest.is_dir() or any(dest.iterdir())):
        raise FileExistsError(f"unpack destination {str(dest)!r} exists and is not an empty folder")


def _publish(tmp: Path, dest: Path) -> None:
    try:
        os.rename(tmp, dest)  # atomic; replaces dest only while it is still an empty folder
    except OSError as exc:
        raise FileExistsError(f"unpack destination {str(dest)!r} changed while unpacking: {exc}") from exc


def _unpack_zip(
    path: Path, size: int, tmp: Path, root_file: str, limits: PackageLimits, who: Culprit
) -> tuple[tuple[str, ...], int, int]:
    with open_zip(path, who) as zf:
        members = scan_members(zf, size, limits, who)
        entry = choose_entry(members, root_file, who)
        written = extract(zf, members, tmp, limits, who)
    sniff(tmp.joinpath(*entry), extension(entry[-1]), who.member("/".join(entry)), limits)
    return entry, len(members.files), written
