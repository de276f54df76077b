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

import contextlib
import copy
import errno
import json
import lzma
import os
import re
import shutil
import stat
import struct
import tempfile
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO, Callable, Iterator, Optional

from . import errors
from .errors import AssetError
from .loader import FORMATS

ASSET_EXTENSIONS: frozenset[str] = frozenset(FORMATS)
"""Extensions (lower case, no dot) of the files an upload may be, or a .zip may be rooted at."""
ARCHIVE_EXTENSION = "zip"
USD_LAYER_EXTENSIONS = frozenset({"usd", "usda", "usdc"})

_CHUNK = 1 << 20            # extraction copy size; also the slack granted past a member's declared size
_HEAD = 4096                # bytes read to recognise a file's content
_NAME_MAX = 255             # bytes in one path component, on every filesystem a worker runs on
_MIN_LOCAL_HEADER = 30      # fixed part of a zip local file header: members closer together than this share bytes
_MAX_GLB_CHUNKS = 64        # glTF defines two chunk types; a GLB with more is walked no further
_MAX_JSON_SNIFF = 64 << 20  # a .gltf larger than this is only checked by its first bytes
_PLY_HEADER_MAX = 64 << 10  # a PLY header is a few hundred bytes; not finding its end in this much means garbage
_USDC_HEADER = 88           # USDC bootstrap: magic, version, table-of-contents offset, reserved words
_ZIP_END_SCAN = 65535 + 22  # the end-of-archive record sits within this many bytes of the end (comment + record)
_READABLE_METHODS = {zipfile.ZIP_STORED: "stored", zipfile.ZIP_DEFLATED: "deflate",
                     zipfile.ZIP_BZIP2: "bzip2", zipfile.ZIP_LZMA: "lzma"}
_ZIP_ENCRYPTED = 0x1
_ZIP_STRONG_ENCRYPTION = 0x40
_SPECIAL_FILES = {stat.S_IFCHR: "character device", stat.S_IFBLK: "block device", stat.S_IFIFO: "named pipe (FIFO)",
                  stat.S_IFSOCK: "socket"}


@dataclass(frozen=True)
class PackageLimits:
    """Bounds on an upload, checked before anything is unpacked (and the byte counts again while unpacking)."""

    max_upload_bytes: int = 2 << 30
    """Size of the uploaded file itself, as received (a .zip counts compressed). Over it: ``too_large``."""
    max_unpacked_bytes: int = 8 << 30
    """Bytes an archive may unpack to, summed over its members: first the sizes the archive declares
    (``too_large``), then the bytes actually written (``archive_bomb``, since headers can lie). Also bounds the
    declared contents of a .usdz."""
    max_files: int = 10_000
    """Members of an archive, files and folders (a .usdz's members too). Over it: ``too_many_files``."""
    max_compression_ratio: float = 200.0
    """Uncompressed / compressed size, per member and for the whole archive against its size on disk: the
    zip-bomb guard. Over it: ``archive_bomb``. Real assets (meshes, textures, JSON) compress 1-20x."""
    max_path_depth: int = 32
    """Components in a member's path (``a/b/c.png`` is 3). Over it: ``path_too_long``."""
    max_path_length: int = 1024
    """Characters in a member's normalised path. Over it: ``path_too_long``."""
    ratio_grace_bytes: int = 1 << 20
    """Members (and whole archives) that unpack to no more than this are exempt from the ratio check: a few
    kilobytes of zeros compress past any ratio yet cannot exhaust anything."""

    def __post_init__(self) -> None:
        for name in ("max_upload_bytes", "max_unpacked_bytes", "max_files", "max_path_depth", "max_path_length",
                     "ratio_grace_bytes"):
            if int(getattr(self, name)) <= 0:
                raise ValueError(f"PackageLimits.{name} must be positive")
        if not self.max_compression_ratio >= 1.0:
            raise ValueError("PackageLimits.max_compression_ratio must be at least 1")


class PackageError(AssetError):
    """An upload was rejected before import. ``code`` is one of :mod:`~nbvh.worker.assets.errors`' constants;
    ``source`` is the uploaded file's name and ``where`` the archive member at fault, when there is one."""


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


# --- public API -------------------------------------------------------------------------------------------------

def inspect_upload(path: Path, filename: str, root_file: str = "", limits: PackageLimits = PackageLimits()) -> None:
    """Cheap validation only (no extraction): raise :class:`PackageError` for what :func:`unpack_upload` would
    reject before writing a byte.

    ``path`` is the upload as the server stored it (its own name does not matter); ``filename`` is the name the
    client gave it, whose extension says what it is. A single asset file is sniffed (:func:`sniff_asset`); a .zip
    has its member list checked and its root file chosen, but member contents are only read by
    :func:`unpack_upload`, which also sniffs the root file once it is on disk.
    """
    who = _Who.upload(filename)
    ext = _upload_kind(filename, who)
    size = _check_upload_file(Path(path), who, limits)
    if ext == ARCHIVE_EXTENSION:
        with _open_zip(Path(path), who) as zf:
            _choose_entry(_scan_members(zf, size, limits, who), root_file, who)
    else:
        _check_single_root_file(filename, root_file, who)
        _sniff(Path(path), ext, who, limits)


def unpack_upload(path: Path, filename: str, dest: Path, root_file: str = "",
                  limits: PackageLimits = PackageLimits()) -> UnpackedAsset:
    """Validate the upload and lay it out in ``dest`` (which must be an empty folder or not exist).

    A single asset file becomes ``dest/<sanitised filename>``, hard-linked to ``path`` when both are on one
    filesystem and the upload is already 0o644, else copied. A .zip is extracted member by member,
    counting the bytes written. Everything is built in a temporary folder next to ``dest`` and renamed into place,
    so a rejected or failed upload leaves nothing behind. Symlinks are never followed or created; files are
    created 0o644, folders 0o755. Raises :class:`PackageError`, or ``FileExistsError`` when ``dest`` is taken.
    """
    who = _Who.upload(filename)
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
            _sniff(Path(path), ext, who, limits)
            entry, files = (sanitise_filename(filename),), 1
            written = _place_file(Path(path), tmp / entry[0], who)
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
    who = _Who.upload(path.name)
    ext = _extension(path.name)
    if ext not in ASSET_EXTENSIONS:
        raise who.error(errors.UNSUPPORTED_FORMAT, f"{_ext_text(ext)} is not an asset type; supported: "
                        f"{_asset_types()}")
    _sniff(path, ext, who, limits)


def sanitise_filename(filename: str) -> str:
    """The client's file name reduced to one safe path component: folders (``/`` or ``\\``; browsers on Windows
    send ``C:\\fakepath\\x.glb``), unprintable characters and leading dots dropped, at most 255 bytes."""
    base = filename.replace("\\", "/").rsplit("/", 1)[-1]
    base = "".join(c for c in base if c.isprintable()).strip()
    ext_len = len(_extension(base))
    stem = base[:-ext_len - 1] if ext_len else base
    suffix = base[len(stem):]  # the extension as sent, case kept
    stem = stem.lstrip(".").strip() or "asset"  # a leading dot would hide the file
    while len((stem + suffix).encode("utf-8")) > _NAME_MAX and len(stem) > 1:
        stem = stem[:-1]
    return stem + suffix


# --- naming the culprit -----------------------------------------------------------------------------------------

@dataclass(frozen=True)
class _Who:
    """Who an error is about: the upload, or one file inside it. Every message starts with ``label``."""

    label: str
    source: str
    where: Optional[str] = None

    @staticmethod
    def upload(filename: str) -> "_Who":
        return _Who(label=repr(filename) if filename else "the upload", source=filename)

    def member(self, name: str) -> "_Who":
        return _Who(label=f"{self.label} member {name!r}", source=self.source, where=name)

    def error(self, code: str, message: str, *, where: Optional[str] = None) -> PackageError:
        return PackageError(code, f"{self.label}: {message}", source=self.source, where=where or self.where)


def _extension(name: str) -> str:
    """Lower-case text after the last dot of the last component ('' when none); '.glb' alone counts as glb."""
    base = name.replace("\\", "/").rsplit("/", 1)[-1]
    return base.rpartition(".")[2].lower() if "." in base else ""


def _ext_text(ext: str) -> str:
    return f"the extension .{ext}" if ext else "a name without an extension"


def _asset_types() -> str:
    return ", ".join("." + f for f in FORMATS)


def _listing(names: list[str], most: int = 8) -> str:
    shown = ", ".join(repr(n) for n in names[:most])
    return shown + (f" and {len(names) - most} more" if len(names) > most else "")


# --- the upload file and the destination ------------------------------------------------------------------------

def _check_upload_file(path: Path, who: _Who, limits: PackageLimits) -> int:
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        raise who.error(errors.NOT_FOUND, "the uploaded file is missing on the server") from None
    if not stat.S_ISREG(st.st_mode):  # lstat: a symlink is refused, never followed
        raise who.error(errors.UNREADABLE, "the upload is not a regular file")
    if st.st_size == 0:
        raise who.error(errors.EMPTY, "the upload is empty (0 bytes)")
    if st.st_size > limits.max_upload_bytes:
        raise who.error(errors.TOO_LARGE, f"the upload is {st.st_size} bytes, over the limit of "
                        f"{limits.max_upload_bytes} bytes")
    return st.st_size


def _upload_kind(filename: str, who: _Who) -> str:
    ext = _extension(filename)
    if ext != ARCHIVE_EXTENSION and ext not in ASSET_EXTENSIONS:
        raise who.error(errors.UNSUPPORTED_FORMAT, f"{_ext_text(ext)} is not an upload type; supported: "
                        f"{_asset_types()}, or .zip of a folder")
    return ext


def _check_single_root_file(filename: str, root_file: str, who: _Who) -> None:
    # A root file only means something inside a .zip; silently ignoring one would hide a client bug.
    if root_file and root_file not in (filename, sanitise_filename(filename)):
        raise who.error(errors.ROOT_FILE_MISSING, f"root_file {root_file!r} was given, but the upload is a single "
                        "asset file, not a .zip", where=root_file)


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


@contextlib.contextmanager
def _open_regular(path: Path, who: _Who) -> Iterator[BinaryIO]:
    """Open a regular file for reading without following a symlink (O_NOFOLLOW) or blocking on a FIFO."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC)
    except FileNotFoundError:
        raise who.error(errors.NOT_FOUND, "the file is missing") from None
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise who.error(errors.UNREADABLE, "is a symbolic link, not a regular file") from None
        raise
    with os.fdopen(fd, "rb") as f:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise who.error(errors.UNREADABLE, "is not a regular file")
        yield f


def _create_file(target: Path) -> BinaryIO:
    # O_EXCL|O_NOFOLLOW: never write through anything already at the target, whatever planted it.
    fd = os.open(target, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644)
    os.fchmod(fd, 0o644)  # the mode above is filtered by the umask; the worker must be able to read the file
    return os.fdopen(fd, "wb")


def _place_file(src: Path, target: Path, who: _Who) -> int:
    # A link shares the upload's inode and so its mode: only link when that already is the mode a copy would get.
    if stat.S_IMODE(os.lstat(src).st_mode) == 0o644:
        try:
            os.link(src, target, follow_symlinks=False)
            return os.lstat(target).st_size
        except OSError:
            pass  # another filesystem, or hard links not permitted: copy instead
    with _open_regular(src, who) as f_in, _create_file(target) as f_out:
        shutil.copyfileobj(f_in, f_out, _CHUNK)
        return f_out.tell()


# --- zip: member list -------------------------------------------------------------------------------------------

@dataclass
class _Members:
    """An archive's members after every check that needs no member data."""

    files: list[tuple[zipfile.ZipInfo, tuple[str, ...]]] = field(default_factory=list)
    dirs: list[tuple[str, ...]] = field(default_factory=list)
    declared_bytes: int = 0


@contextlib.contextmanager
def _open_zip(path: Path, who: _Who) -> Iterator[zipfile.ZipFile]:
    with _open_regular(path, who) as f:
        head = f.read(_HEAD)
        size = os.fstat(f.fileno()).st_size
        with _zip_from(f, head, size, who, "a ZIP archive") as zf:
            yield zf


def _zip_from(f: BinaryIO, head: bytes, size: int, who: _Who, expected: str) -> zipfile.ZipFile:
    f.seek(0)
    try:
        return zipfile.ZipFile(f)
    except NotImplementedError as exc:  # e.g. a member needing a newer ZIP version than zipfile reads
        raise who.error(errors.UNSUPPORTED_FORMAT, f"the ZIP uses a feature that cannot be read: {exc}") from None
    except (zipfile.BadZipFile, EOFError, ValueError, struct.error, OverflowError) as exc:
        if not head.startswith(b"PK"):
            raise _mismatch(head, who, expected) from None
        f.seek(max(0, size - _ZIP_END_SCAN))
        if b"PK\x05\x06" not in f.read():
            raise who.error(errors.TRUNCATED, "truncated ZIP: the end-of-archive record is missing, so the upload "
                            "was probably cut off") from None
        raise who.error(errors.UNREADABLE, f"corrupt ZIP: {exc}") from None


def _scan_members(zf: zipfile.ZipFile, archive_size: int, limits: PackageLimits, who: _Who) -> _Members:
    infos = zf.infolist()
    if len(infos) > limits.max_files:
        raise who.error(errors.TOO_MANY_FILES, f"the archive has {len(infos)} members, over the limit of "
                        f"{limits.max_files}")
    members, seen = _Members(), {}
    for info in infos:
        if _is_top_folder_entry(info.orig_filename):
            continue
        parts = _member_parts(info.orig_filename, limits, who)
        if parts in seen:
            raise who.error(errors.UNSAFE_ARCHIVE, f"member {info.orig_filename!r} is in the archive twice (also as "
                            f"{seen[parts]!r}); which copy wins would depend on the tool", where=info.orig_filename)
        seen[parts] = info.orig_filename
        if _is_folder(info, who):
            members.dirs.append(parts)
            continue
        _check_member_data(info, limits, who)
        members.files.append((info, parts))
        members.declared_bytes += info.file_size
    _check_file_folder_clash(members, who)
    _check_overlap(infos, who)
    _check_totals(members, archive_size, limits, who)
    return members


def _name_problem(name: str) -> Optional[str]:
    """Why ``name`` cannot be a path inside the unpack folder, or None. Backslashes count as separators, since
    Windows tools write them, so ``..\\..\\x`` escapes just as ``../../x`` does."""
    if "\x00" in name:
        return "contains a NUL byte"
    if any(not c.isprintable() for c in name):
        return "contains control characters"
    slashed = name.replace("\\", "/")
    if slashed.startswith("/"):
        return "is an absolute path"
    if re.match(r"[A-Za-z]:", slashed):
        return "starts with a drive letter"
    if ".." in slashed.split("/"):
        return "has a '..' component, which would escape the unpack folder"
    if not _parts(name):
        return "is empty"
    return None


def _is_top_folder_entry(name: str) -> bool:
    # "./" names the unpack folder itself (some tools store it); harmless, unlike "/", which stays an absolute path.
    return not _parts(name) and name.replace("\\", "/").endswith("/") and not name.startswith(("/", "\\"))


def _parts(name: str) -> tuple[str, ...]:
    return tuple(p for p in name.replace("\\", "/").split("/") if p not in ("", "."))


def _member_parts(name: str, limits: PackageLimits, who: _Who) -> tuple[str, ...]:
    problem = _name_problem(name)
    if problem:
        raise who.error(errors.UNSAFE_ARCHIVE, f"member {name!r} {problem}", where=name)
    parts = _parts(name)
    if len(parts) > limits.max_path_depth:
        raise who.error(errors.PATH_TOO_LONG, f"member {name!r} is nested {len(parts)} levels deep, over the limit "
                        f"of {limits.max_path_depth}", where=name)
    if len("/".join(parts)) > limits.max_path_length:
        raise who.error(errors.PATH_TOO_LONG, f"member {name[:80]!r}... has a {len('/'.join(parts))}-character "
                        f"path, over the limit of {limits.max_path_length}", where=name)
    for part in parts:
        if len(part.encode("utf-8", "surrogateescape")) > _NAME_MAX:
            raise who.error(errors.PATH_TOO_LONG, f"member {name[:80]!r}... has a path component longer than "
                            f"{_NAME_MAX} bytes, which no filesystem can store", where=name)
    return parts


def _is_folder(info: zipfile.ZipInfo, who: _Who) -> bool:
    """True for a folder entry; raise for links and other non-regular members (a Unix mode in external_attr)."""
    kind = stat.S_IFMT(info.external_attr >> 16)
    name = info.orig_filename
    if kind == stat.S_IFLNK:
        raise who.error(errors.UNSAFE_ARCHIVE, f"member {name!r} is a symbolic link; links could point anywhere on "
                        "the worker, so archives must hold regular files only", where=name)
    if kind in _SPECIAL_FILES:
        raise who.error(errors.UNSAFE_ARCHIVE, f"member {name!r} is a {_SPECIAL_FILES[kind]}, not a regular file",
                        where=name)
    return kind == stat.S_IFDIR or name.replace("\\", "/").endswith("/")


def _check_member_data(info: zipfile.ZipInfo, limits: PackageLimits, who: _Who) -> None:
    name = info.orig_filename
    if info.flag_bits & (_ZIP_ENCRYPTED | _ZIP_STRONG_ENCRYPTION):
        raise who.error(errors.ENCRYPTED, f"member {name!r} is encrypted; upload archives without a password",
                        where=name)
    if info.compress_type not in _READABLE_METHODS:
        raise who.error(errors.UNSUPPORTED_FORMAT, f"member {name!r} uses compression method {info.compress_type}, "
                        f"which cannot be read; use one of {', '.join(_READABLE_METHODS.values())}", where=name)
    if info.file_size > limits.max_unpacked_bytes:
        raise who.error(errors.TOO_LARGE, f"member {name!r} declares {info.file_size} bytes uncompressed, over the "
                        f"limit of {limits.max_unpacked_bytes} bytes for the whole archive", where=name)
    ratio = info.file_size / max(info.compress_size, 1)
    if info.file_size > limits.ratio_grace_bytes and ratio > limits.max_compression_ratio:
        raise who.error(errors.ARCHIVE_BOMB, f"member {name!r} declares {info.file_size} bytes from "
                        f"{info.compress_size} compressed, a compression ratio of {ratio:.0f}, over the limit of "
                        f"{limits.max_compression_ratio:g}", where=name)


def _check_file_folder_clash(members: _Members, who: _Who) -> None:
    files = {parts: info.orig_filename for info, parts in members.files}
    for info, parts in members.files:
        for i in range(1, len(parts)):
            if parts[:i] in files:
                raise who.error(errors.UNSAFE_ARCHIVE, f"member {info.orig_filename!r} needs "
                                f"{'/'.join(parts[:i])!r} to be a folder, but the archive also has it as a file "
                                f"({files[parts[:i]]!r})", where=info.orig_filename)


def _check_overlap(infos: list[zipfile.ZipInfo], who: _Who) -> None:
    # Members whose compressed data overlap let a small archive list the same bytes many times over: the
    # "overlapping files" zip bomb. Honest archives store each member's header and data before the next begins.
    ordered = sorted(infos, key=lambda i: i.header_offset)
    for a, b in zip(ordered, ordered[1:]):
        if a.header_offset + _MIN_LOCAL_HEADER + a.compress_size > b.header_offset:
            raise who.error(errors.ARCHIVE_BOMB, f"members {a.orig_filename!r} and {b.orig_filename!r} overlap: the "
                            f"first's {a.compress_size} compressed bytes run past where the second starts, a zip-bomb "
                            "construction", where=a.orig_filename)


def _check_totals(members: _Members, archive_size: int, limits: PackageLimits, who: _Who) -> None:
    total = members.declared_bytes
    if total > limits.max_unpacked_bytes:
        raise who.error(errors.TOO_LARGE, f"the archive declares {total} bytes uncompressed over "
                        f"{len(members.files)} files, over the limit of {limits.max_unpacked_bytes} bytes")
    ratio = total / max(archive_size, 1)
    if total > limits.ratio_grace_bytes and ratio > limits.max_compression_ratio:
        raise who.error(errors.ARCHIVE_BOMB, f"the archive declares {total} bytes uncompressed from {archive_size} "
                        f"bytes, a compression ratio of {ratio:.0f}, over the limit of "
                        f"{limits.max_compression_ratio:g}")
    if not members.files:
        raise who.error(errors.EMPTY, "the archive holds no files")


# --- zip: the root file -----------------------------------------------------------------------------------------

def _is_os_metadata(parts: tuple[str, ...]) -> bool:
    # Finder's "Compress" adds __MACOSX/._name twins of every file; they are not second assets.
    return parts[0] == "__MACOSX" or parts[-1].startswith("._")


def _choose_entry(members: _Members, root_file: str, who: _Who) -> tuple[str, ...]:
    files = {parts: info.orig_filename for info, parts in members.files}
    candidates = sorted("/".join(p) for p in files
                        if _extension(p[-1]) in ASSET_EXTENSIONS and not _is_os_metadata(p))
    if root_file:
        return _find_root_file(files, candidates, root_file, who)
    if len(candidates) == 1:
        return _parts(candidates[0])
    if not candidates:
        raise who.error(errors.NOT_AN_ASSET, f"the archive holds no asset file ({_asset_types()}); it holds "
                        f"{_listing(sorted('/'.join(p) for p in files))}")
    raise who.error(errors.ROOT_FILE_AMBIGUOUS, f"the archive holds {len(candidates)} asset files "
                    f"({_listing(candidates)}); name the one to import as root_file")


def _find_root_file(files: dict[tuple[str, ...], str], candidates: list[str], root_file: str,
                    who: _Who) -> tuple[str, ...]:
    problem = _name_problem(root_file)
    if problem:
        raise who.error(errors.ROOT_FILE_MISSING, f"root_file {root_file!r} {problem}; it must be a path inside the "
                        "archive", where=root_file)
    parts = _parts(root_file)
    if parts in files:
        ext = _extension(parts[-1])
        if ext not in ASSET_EXTENSIONS:
            raise who.error(errors.NOT_AN_ASSET, f"root_file {root_file!r} is not an asset file ({_ext_text(ext)}); "
                            f"asset types: {_asset_types()}", where=root_file)
        return parts
    if any(p[:len(parts)] == parts for p in files):
        raise who.error(errors.ROOT_FILE_MISSING, f"root_file {root_file!r} is a folder in the archive, not a file",
                        where=root_file)
    wanted = "/".join(parts).lower()
    near = [c for c in candidates if c.lower() == wanted or c.rsplit("/", 1)[-1].lower() == parts[-1].lower()]
    hint = f"did you mean {_listing(near)}?" if near else (
        f"its asset files are {_listing(candidates)}" if candidates else "it holds no asset file")
    raise who.error(errors.ROOT_FILE_MISSING, f"root_file {root_file!r} is not in the archive; {hint}",
                    where=root_file)


# --- zip: extraction --------------------------------------------------------------------------------------------

def _unpack_zip(path: Path, size: int, tmp: Path, root_file: str, limits: PackageLimits,
                who: _Who) -> tuple[tuple[str, ...], int, int]:
    with _open_zip(path, who) as zf:
        members = _scan_members(zf, size, limits, who)
        entry = _choose_entry(members, root_file, who)
        written = _extract(zf, members, tmp, limits, who)
    _sniff(tmp.joinpath(*entry), _extension(entry[-1]), who.member("/".join(entry)), limits)
    return entry, len(members.files), written


def _extract(zf: zipfile.ZipFile, members: _Members, tmp: Path, limits: PackageLimits, who: _Who) -> int:
    made: set[tuple[str, ...]] = set()
    for parts in members.dirs:
        _make_folders(tmp, parts, made)
    total = 0
    for info, parts in members.files:
        _make_folders(tmp, parts[:-1], made)
        total += _extract_member(zf, info, tmp.joinpath(*parts), limits, limits.max_unpacked_bytes - total, who)
    return total


def _make_folders(tmp: Path, parts: tuple[str, ...], made: set[tuple[str, ...]]) -> None:
    for i in range(1, len(parts) + 1):
        if parts[:i] in made:
            continue
        folder = tmp.joinpath(*parts[:i])
        os.mkdir(folder, 0o755)  # names were checked unique and clash-free, so this never finds something there
        os.chmod(folder, 0o755)  # not filtered by the umask
        made.add(parts[:i])


def _extract_member(zf: zipfile.ZipFile, info: zipfile.ZipInfo, target: Path, limits: PackageLimits, budget: int,
                    who: _Who) -> int:
    name = info.orig_filename
    written = 0
    with _create_file(target) as out:
        for chunk in _member_chunks(zf, info, who.member(name)):
            written += len(chunk)
            if written > info.file_size:
                raise who.error(errors.ARCHIVE_BOMB, f"member {name!r} decompresses past the {info.file_size} bytes "
                                "its header declares; the header lies about the size", where=name)
            if written > budget:
                raise who.error(errors.ARCHIVE_BOMB, f"unpacking stopped in member {name!r}: more than "
                                f"{limits.max_unpacked_bytes} bytes written in all", where=name)
            out.write(chunk)
    if written != info.file_size:
        raise who.error(errors.UNREADABLE, f"member {name!r} holds {written} bytes but its header declares "
                        f"{info.file_size}", where=name)
    return written


def _member_chunks(zf: zipfile.ZipFile, info: zipfile.ZipInfo, who: _Who) -> Iterator[bytes]:
    # zipfile stops reading at the declared size and then reports a CRC mismatch, so a header that understates the
    # size would look like mere corruption. Reading through a copy that allows some slack lets the caller *see*
    # the extra bytes and count them, which also holds should a zipfile version ever stop enforcing the size.
    probe = copy.copy(info)
    probe.file_size = info.file_size + _CHUNK + 1
    try:
        with zf.open(probe) as src:
            while chunk := src.read(_CHUNK):
                yield chunk
    except EOFError:
        raise who.error(errors.TRUNCATED, "the compressed data ends early; the archive was probably cut "
                        "off") from None
    except zipfile.BadZipFile as exc:
        raise who.error(errors.UNREADABLE, f"corrupt member: {exc}") from None
    except NotImplementedError as exc:
        raise who.error(errors.UNSUPPORTED_FORMAT, f"cannot be read: {exc}") from None
    except (zlib.error, lzma.LZMAError, OSError) as exc:  # bz2 reports bad data as OSError
        raise who.error(errors.UNREADABLE, f"corrupt compressed data: {exc}") from None


# --- content sniffing -------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class _Probe:
    """One open file being sniffed: its first bytes, its size, and who to blame."""

    f: BinaryIO
    head: bytes
    size: int
    who: _Who
    limits: PackageLimits

    def read_at(self, offset: int, n: int) -> bytes:
        self.f.seek(offset)
        return self.f.read(n)

    def error(self, code: str, message: str) -> PackageError:
        return self.who.error(code, message)


def _sniff(path: Path, ext: str, who: _Who, limits: PackageLimits) -> None:
    with _open_regular(path, who) as f:
        size = os.fstat(f.fileno()).st_size
        if size == 0:
            raise who.error(errors.EMPTY, "the file is empty (0 bytes)")
        _SNIFFERS[ext](_Probe(f, f.read(_HEAD), size, who, limits))


# (magic, description, is an asset type) for content that turns up under a wrong extension.
_SIGNATURES: tuple[tuple[bytes, str, bool], ...] = (
    (b"\x89PNG\r\n\x1a\n", "a PNG image", False), (b"\xff\xd8\xff", "a JPEG image", False),
    (b"GIF87a", "a GIF image", False), (b"GIF89a", "a GIF image", False), (b"II*\x00", "a TIFF image", False),
    (b"MM\x00*", "a TIFF image", False), (b"v/1\x01", "an OpenEXR image", False), (b"%PDF-", "a PDF document", False),
    (b"\x1f\x8b", "a gzip archive", False), (b"PK\x03\x04", "a ZIP archive", False),
    (b"PK\x05\x06", "an empty ZIP archive", False), (b"7z\xbc\xaf\x27\x1c", "a 7-Zip archive", False),
    (b"Rar!\x1a\x07", "a RAR archive", False), (b"\x7fELF", "an ELF executable", False),
    (b"Kaydara FBX Binary", "an FBX file (not a supported format)", False),
    (b"glTF", "a binary glTF (GLB) file", True), (b"PXR-USDC", "a binary USD (USDC) file", True),
    (b"#usda", "a text USD (USDA) file", True), (b"ply\n", "a PLY file", True), (b"ply\r\n", "a PLY file", True),
)


def _looks_text(head: bytes) -> bool:
    # Text formats may be in any 8-bit encoding, so "text" means no control bytes other than whitespace and ESC.
    return not any(b < 9 or (13 < b < 32 and b != 27) for b in head)


def _describe(head: bytes) -> Optional[tuple[str, bool]]:
    for magic, what, is_asset in _SIGNATURES:
        if head.startswith(magic):
            return what, is_asset
    if head[:4] == b"RIFF" and head[8:12] == b"WEBP":
        return "a WebP image", False
    if _looks_text(head):
        body = head.lstrip(b"\xef\xbb\xbf \t\r\n")
        return ("JSON text (a .gltf?)", True) if body.startswith(b"{") else ("text", False)
    return None


def _mismatch(head: bytes, who: _Who, expected: str) -> PackageError:
    found = _describe(head)
    if found is None:
        return who.error(errors.UNREADABLE, f"not {expected}: unrecognised content starting {head[:8]!r}")
    what, is_asset = found
    if is_asset:
        return who.error(errors.UNREADABLE, f"the content is {what}, not {expected}; rename the file with the "
                         "matching extension")
    return who.error(errors.NOT_AN_ASSET, f"the content is {what}, not {expected}")


def _sniff_glb(p: _Probe) -> None:
    if not p.head.startswith(b"glTF"):
        raise _mismatch(p.head, p.who, "a binary glTF (GLB) file")
    if p.size < 12:
        raise p.error(errors.TRUNCATED, f"truncated GLB: {p.size} bytes, shorter than the 12-byte GLB header")
    version, length = struct.unpack_from("<II", p.head, 4)
    if version != 2:
        raise p.error(errors.UNREADABLE, f"GLB container version {version}; only glTF 2.0 is supported")
    if length > p.size:
        raise p.error(errors.TRUNCATED, f"truncated GLB: the header declares {length} bytes but the file has "
                      f"{p.size}")
    if length < 20:
        raise p.error(errors.UNREADABLE, f"corrupt GLB: the header declares {length} bytes, too few for a JSON chunk")
    _walk_glb_chunks(p, length)


def _walk_glb_chunks(p: _Probe, length: int) -> None:
    offset, index = 12, 0
    while offset < length and index < _MAX_GLB_CHUNKS:
        if offset + 8 > length:
            raise p.error(errors.UNREADABLE, f"corrupt GLB: {length - offset} stray bytes at byte {offset}, too few "
                          "for a chunk header")
        chunk_len, chunk_type = struct.unpack("<II", p.read_at(offset, 8))
        if offset + 8 + chunk_len > length:
            raise p.error(errors.TRUNCATED, f"truncated GLB: chunk {index} at byte {offset} declares {chunk_len} "
                          f"bytes, but only {length - offset - 8} remain")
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
        raise p.error(errors.NOT_AN_ASSET, "valid JSON, but not a glTF document (no \"asset\" object)")


def _sniff_gltf(p: _Probe) -> None:
    if not p.head.lstrip(b"\xef\xbb\xbf \t\r\n").startswith(b"{"):
        raise _mismatch(p.head, p.who, "a glTF JSON file")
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
            raise p.error(errors.TRUNCATED, f"the JSON stops before the document ends ({exc.msg}); the file was "
                          "probably cut off") from None
        raise p.error(errors.UNREADABLE, f"not valid JSON: {exc.msg} at line {exc.lineno} column "
                      f"{exc.colno}") from None
    _check_gltf_doc(p, doc)


def _sniff_obj(p: _Probe) -> None:
    if not _looks_text(p.head):
        raise _mismatch(p.head, p.who, "an OBJ file (a text format)")


def _sniff_ply(p: _Probe) -> None:
    if not re.match(rb"ply\r?\n", p.head):
        raise _mismatch(p.head, p.who, "a PLY file")
    if b"end_header" not in p.read_at(0, _PLY_HEADER_MAX):
        if p.size <= _PLY_HEADER_MAX:
            raise p.error(errors.TRUNCATED, "the PLY header has no end_header line; the file was probably cut off")
        raise p.error(errors.UNREADABLE, f"no PLY end_header line in the first {_PLY_HEADER_MAX} bytes")


def _sniff_stl(p: _Probe) -> None:
    found = _describe(p.head)
    if found and found[0] != "text" and not found[0].startswith("JSON"):  # an 80-byte binary STL header is free text
        raise _mismatch(p.head, p.who, "an STL file")
    triangles = struct.unpack_from("<I", p.head, 80)[0] if p.size >= 84 else 0
    expected = 84 + 50 * triangles
    if p.size >= 84 and expected == p.size:
        return
    if p.head.lstrip().lower().startswith(b"solid") and _looks_text(p.head):
        if b"endsolid" not in p.read_at(max(0, p.size - 1024), 1024).lower():
            raise p.error(errors.TRUNCATED, "ASCII STL without its closing endsolid line; the file was probably "
                          "cut off")
        return
    if _looks_text(p.head):
        raise _mismatch(p.head, p.who, "an STL file")
    if p.size < 84:
        raise p.error(errors.TRUNCATED, f"truncated STL: {p.size} bytes, shorter than the 84-byte binary STL header")
    if expected > p.size:
        raise p.error(errors.TRUNCATED, f"truncated binary STL: it declares {triangles} triangles ({expected} bytes) "
                      f"but the file has {p.size}")
    # Longer than declared: trailing bytes after the triangles, which STL readers ignore.


def _sniff_usda(p: _Probe) -> None:
    if not p.head.startswith(b"#usda"):
        raise _mismatch(p.head, p.who, "a text USD (USDA) file, which starts with '#usda'")


def _sniff_usdc(p: _Probe) -> None:
    if not p.head.startswith(b"PXR-USDC"):
        raise _mismatch(p.head, p.who, "a binary USD (USDC) file, which starts with 'PXR-USDC'")
    if p.size < _USDC_HEADER:
        raise p.error(errors.TRUNCATED, f"truncated USDC: {p.size} bytes, shorter than the {_USDC_HEADER}-byte "
                      "header")
    toc = struct.unpack_from("<q", p.head, 16)[0]
    if toc >= p.size:
        raise p.error(errors.TRUNCATED, f"truncated USDC: its table of contents is at byte {toc} but the file has "
                      f"{p.size} bytes")
    if toc < _USDC_HEADER:
        raise p.error(errors.UNREADABLE, f"corrupt USDC: its table of contents offset {toc} lies inside the header")


def _sniff_usd(p: _Probe) -> None:
    if p.head.startswith(b"PXR-USDC"):
        _sniff_usdc(p)
    elif p.head.startswith(b"#usda"):
        _sniff_usda(p)
    else:
        raise _mismatch(p.head, p.who, "a USD file (USDA text or USDC binary)")


def _sniff_usdz(p: _Probe) -> None:
    with _zip_from(p.f, p.head, p.size, p.who, "a USDZ package (a ZIP archive)") as zf:
        members = _scan_members(zf, p.size, p.limits, p.who)
        for info, _ in members.files:
            if info.compress_type != zipfile.ZIP_STORED:
                raise p.who.error(errors.UNREADABLE, f"member {info.orig_filename!r} is compressed "
                                  f"({_READABLE_METHODS[info.compress_type]}); USD reads only uncompressed package "
                                  "members", where=info.orig_filename)
        _check_usdz_layer(zf, zf.infolist()[0], p.who)


def _check_usdz_layer(zf: zipfile.ZipFile, first: zipfile.ZipInfo, who: _Who) -> None:
    # The USDZ spec makes the first member the package's root layer; USD opens that one and nothing else first.
    name = first.orig_filename
    ext = _extension(name)
    if first.is_dir() or ext not in USD_LAYER_EXTENSIONS:
        raise who.error(errors.NOT_AN_ASSET, f"a USDZ package must begin with its USD layer, but its first member "
                        f"is {name!r}", where=name)
    chunks = _member_chunks(zf, first, who.member(name))
    head = next(chunks, b"")[:8]
    chunks.close()
    ok = {"usdc": (b"PXR-USDC",), "usda": (b"#usda",), "usd": (b"PXR-USDC", b"#usda")}[ext]
    if not head.startswith(ok):
        raise who.error(errors.UNREADABLE, f"its root layer {name!r} is not a {ext.upper()} layer (it starts "
                        f"{head!r})", where=name)


_SNIFFERS: dict[str, Callable[[_Probe], None]] = {
    "glb": _sniff_glb, "gltf": _sniff_gltf, "obj": _sniff_obj, "ply": _sniff_ply, "stl": _sniff_stl,
    "usda": _sniff_usda, "usdc": _sniff_usdc, "usd": _sniff_usd, "usdz": _sniff_usdz,
}
assert set(_SNIFFERS) == ASSET_EXTENSIONS, "every importable format needs a sniffer"
