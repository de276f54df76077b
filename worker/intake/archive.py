"""A .zip as an upload (or a .usdz as a package): its member list checked without reading member data (names,
links, encryption, methods, declared sizes and ratios, overlaps), its root file chosen, its members extracted
while counting the bytes actually written. Reading is Python's :mod:`zipfile`."""

from __future__ import annotations

import contextlib
import copy
import itertools
import lzma
import os
import re
import stat
import struct
import zipfile
import zlib
from collections.abc import Generator, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

from . import errors
from .culprit import Culprit, listing
from .files import CHUNK, create_file, open_regular
from .formats import ASSET_EXTENSIONS, asset_types, extension, extension_text
from .limits import PackageLimits
from .signatures import mismatch

HEAD = 4096
"""Bytes read to recognise a file's content."""
NAME_MAX = 255
"""Bytes in one path component, on every filesystem a worker runs on."""
_MIN_LOCAL_HEADER = 30  # fixed part of a zip local file header: members closer together than this share bytes
_ZIP_END_SCAN = 65535 + 22  # the end-of-archive record sits within this many bytes of the end (comment + record)
READABLE_METHODS = {
    zipfile.ZIP_STORED: "stored",
    zipfile.ZIP_DEFLATED: "deflate",
    zipfile.ZIP_BZIP2: "bzip2",
    zipfile.ZIP_LZMA: "lzma",
}
_ZIP_ENCRYPTED = 0x1
_ZIP_STRONG_ENCRYPTION = 0x40
_SPECIAL_FILES = {
    stat.S_IFCHR: "character device",
    stat.S_IFBLK: "block device",
    stat.S_IFIFO: "named pipe (FIFO)",
    stat.S_IFSOCK: "socket",
}


@dataclass
class Members:
    """An archive's members after every check that needs no member data."""

    files: list[tuple[zipfile.ZipInfo, tuple[str, ...]]] = field(default_factory=list)
    dirs: list[tuple[str, ...]] = field(default_factory=list)
    declared_bytes: int = 0


@contextlib.contextmanager
def open_zip(path: Path, who: Culprit) -> Iterator[zipfile.ZipFile]:
    with open_regular(path, who) as f:
        head = f.read(HEAD)
        size = os.fstat(f.fileno()).st_size
        with zip_from(f, head, size, who, "a ZIP archive") as zf:
            yield zf


def zip_from(f: BinaryIO, head: bytes, size: int, who: Culprit, expected: str) -> zipfile.ZipFile:
    f.seek(0)
    try:
        return zipfile.ZipFile(f)
    except NotImplementedError as exc:  # e.g. a member needing a newer ZIP version than zipfile reads
        raise who.error(errors.UNSUPPORTED_FORMAT, f"the ZIP uses a feature that cannot be read: {exc}") from None
    except (zipfile.BadZipFile, EOFError, ValueError, struct.error, OverflowError) as exc:
        if not head.startswith(b"PK"):
            raise mismatch(head, who, expected) from None
        f.seek(max(0, size - _ZIP_END_SCAN))
        if b"PK\x05\x06" not in f.read():
            raise who.error(
                errors.TRUNCATED,
                "truncated ZIP: the end-of-archive record is missing, so the upload was probably cut off",
            ) from None
        raise who.error(errors.UNREADABLE, f"corrupt ZIP: {exc}") from None


def scan_members(zf: zipfile.ZipFile, archive_size: int, limits: PackageLimits, who: Culprit) -> Members:
    infos = zf.infolist()
    if len(infos) > limits.max_files:
        raise who.error(
            errors.TOO_MANY_FILES, f"the archive has {len(infos)} members, over the limit of {limits.max_files}"
        )
    members = Members()
    seen: dict[tuple[str, ...], str] = {}
    for info in infos:
        if _is_top_folder_entry(info.orig_filename):
            continue
        parts = _member_parts(info.orig_filename, limits, who)
        if parts in seen:
            raise who.error(
                errors.UNSAFE_ARCHIVE,
                f"member {info.orig_filename!r} is in the archive twice (also as "
                f"{seen[parts]!r}); which copy wins would depend on the tool",
                where=info.orig_filename,
            )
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


def name_problem(name: str) -> str | None:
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
    if not path_parts(name):
        return "is empty"
    return None


def _is_top_folder_entry(name: str) -> bool:
    # "./" names the unpack folder itself (some tools store it); harmless, unlike "/", which stays an absolute path.
    return not path_parts(name) and name.replace("\\", "/").endswith("/") and not name.startswith(("/", "\\"))


def path_parts(name: str) -> tuple[str, ...]:
    return tuple(p for p in name.replace("\\", "/").split("/") if p not in ("", "."))


def _member_parts(name: str, limits: PackageLimits, who: Culprit) -> tuple[str, ...]:
    problem = name_problem(name)
    if problem:
        raise who.error(errors.UNSAFE_ARCHIVE, f"member {name!r} {problem}", where=name)
    parts = path_parts(name)
    if len(parts) > limits.max_path_depth:
        raise who.error(
            errors.PATH_TOO_LONG,
            f"member {name!r} is nested {len(parts)} levels deep, over the limit of {limits.max_path_depth}",
            where=name,
        )
    if len("/".join(parts)) > limits.max_path_length:
        raise who.error(
            errors.PATH_TOO_LONG,
            f"member {name[:80]!r}... has a {len('/'.join(parts))}-character "
            f"path, over the limit of {limits.max_path_length}",
            where=name,
        )
    for part in parts:
        if len(part.encode("utf-8", "surrogateescape")) > NAME_MAX:
            raise who.error(
                errors.PATH_TOO_LONG,
                f"member {name[:80]!r}... has a path component longer than "
                f"{NAME_MAX} bytes, which no filesystem can store",
                where=name,
            )
    return parts


def _is_folder(info: zipfile.ZipInfo, who: Culprit) -> bool:
    """True for a folder entry; raise for links and other non-regular members (a Unix mode in external_attr)."""
    kind = stat.S_IFMT(info.external_attr >> 16)
    name = info.orig_filename
    if kind == stat.S_IFLNK:
        raise who.error(
            errors.UNSAFE_ARCHIVE,
            f"member {name!r} is a symbolic link; links could point anywhere on "
            "the worker, so archives must hold regular files only",
            where=name,
        )
    if kind in _SPECIAL_FILES:
        raise who.error(
            errors.UNSAFE_ARCHIVE, f"member {name!r} is a {_SPECIAL_FILES[kind]}, not a regular file", where=name
        )
    return kind == stat.S_IFDIR or name.replace("\\", "/").endswith("/")


def _check_member_data(info: zipfile.ZipInfo, limits: PackageLimits, who: Culprit) -> None:
    name = info.orig_filename
    if info.flag_bits & (_ZIP_ENCRYPTED | _ZIP_STRONG_ENCRYPTION):
        raise who.error(
            errors.ENCRYPTED, f"member {name!r} is encrypted; upload archives without a password", where=name
        )
    if info.compress_type not in READABLE_METHODS:
        raise who.error(
            errors.UNSUPPORTED_FORMAT,
            f"member {name!r} uses compression method {info.compress_type}, "
            f"which cannot be read; use one of {', '.join(READABLE_METHODS.values())}",
            where=name,
        )
    if info.file_size > limits.max_unpacked_bytes:
        raise who.error(
            errors.TOO_LARGE,
            f"member {name!r} declares {info.file_size} bytes uncompressed, over the "
            f"limit of {limits.max_unpacked_bytes} bytes for the whole archive",
            where=name,
        )
    ratio = info.file_size / max(info.compress_size, 1)
    if info.file_size > limits.ratio_grace_bytes and ratio > limits.max_compression_ratio:
        raise who.error(
            errors.ARCHIVE_BOMB,
            f"member {name!r} declares {info.file_size} bytes from "
            f"{info.compress_size} compressed, a compression ratio of {ratio:.0f}, over the limit of "
            f"{limits.max_compression_ratio:g}",
            where=name,
        )


def _check_file_folder_clash(members: Members, who: Culprit) -> None:
    files = {parts: info.orig_filename for info, parts in members.files}
    for info, parts in members.files:
        for i in range(1, len(parts)):
            if parts[:i] in files:
                raise who.error(
                    errors.UNSAFE_ARCHIVE,
                    f"member {info.orig_filename!r} needs "
                    f"{'/'.join(parts[:i])!r} to be a folder, but the archive also has it as a file "
                    f"({files[parts[:i]]!r})",
                    where=info.orig_filename,
                )


def _check_overlap(infos: list[zipfile.ZipInfo], who: Culprit) -> None:
    # Members whose compressed data overlap let a small archive list the same bytes many times over: the
    # "overlapping files" zip bomb. Honest archives store each member's header and data before the next begins.
    ordered = sorted(infos, key=lambda i: i.header_offset)
    for a, b in itertools.pairwise(ordered):
        if a.header_offset + _MIN_LOCAL_HEADER + a.compress_size > b.header_offset:
            raise who.error(
                errors.ARCHIVE_BOMB,
                f"members {a.orig_filename!r} and {b.orig_filename!r} overlap: the "
                f"first's {a.compress_size} compressed bytes run past where the second starts, a zip-bomb "
                "construction",
                where=a.orig_filename,
            )


def _check_totals(members: Members, archive_size: int, limits: PackageLimits, who: Culprit) -> None:
    total = members.declared_bytes
    if total > limits.max_unpacked_bytes:
        raise who.error(
            errors.TOO_LARGE,
            f"the archive declares {total} bytes uncompressed over "
            f"{len(members.files)} files, over the limit of {limits.max_unpacked_bytes} bytes",
        )
    ratio = total / max(archive_size, 1)
    if total > limits.ratio_grace_bytes and ratio > limits.max_compression_ratio:
        raise who.error(
            errors.ARCHIVE_BOMB,
            f"the archive declares {total} bytes uncompressed from {archive_size} "
            f"bytes, a compression ratio of {ratio:.0f}, over the limit of "
            f"{limits.max_compression_ratio:g}",
        )
    if not members.files:
        raise who.error(errors.EMPTY, "the archive holds no files")


def _is_os_metadata(parts: tuple[str, ...]) -> bool:
    # Finder's "Compress" adds __MACOSX/._name twins of every file; they are not second assets.
    return parts[0] == "__MACOSX" or parts[-1].startswith("._")


def choose_entry(members: Members, root_file: str, who: Culprit) -> tuple[str, ...]:
    files = {parts: info.orig_filename for info, parts in members.files}
    candidates = sorted("/".join(p) for p in files if extension(p[-1]) in ASSET_EXTENSIONS and not _is_os_metadata(p))
    if root_file:
        return _find_root_file(files, candidates, root_file, who)
    if len(candidates) == 1:
        return path_parts(candidates[0])
    if not candidates:
        raise who.error(
            errors.NOT_AN_ASSET,
            f"the archive holds no asset file ({asset_types()}); it holds "
            f"{listing(sorted('/'.join(p) for p in files))}",
        )
    raise who.error(
        errors.ROOT_FILE_AMBIGUOUS,
        f"the archive holds {len(candidates)} asset files ({listing(candidates)}); name the one to import as root_file",
    )


def _find_root_file(
    files: dict[tuple[str, ...], str], candidates: list[str], root_file: str, who: Culprit
) -> tuple[str, ...]:
    problem = name_problem(root_file)
    if problem:
        raise who.error(
            errors.ROOT_FILE_MISSING,
            f"root_file {root_file!r} {problem}; it must be a path inside the archive",
            where=root_file,
        )
    parts = path_parts(root_file)
    if parts in files:
        ext = extension(parts[-1])
        if ext not in ASSET_EXTENSIONS:
            raise who.error(
                errors.NOT_AN_ASSET,
                f"root_file {root_file!r} is not an asset file ({extension_text(ext)}); asset types: {asset_types()}",
                where=root_file,
            )
        return parts
    if any(p[: len(parts)] == parts for p in files):
        raise who.error(
            errors.ROOT_FILE_MISSING, f"root_file {root_file!r} is a folder in the archive, not a file", where=root_file
        )
    wanted = "/".join(parts).lower()
    near = [c for c in candidates if c.lower() == wanted or c.rsplit("/", 1)[-1].lower() == parts[-1].lower()]
    hint = (
        f"did you mean {listing(near)}?"
        if near
        else (f"its asset files are {listing(candidates)}" if candidates else "it holds no asset file")
    )
    raise who.error(errors.ROOT_FILE_MISSING, f"root_file {root_file!r} is not in the archive; {hint}", where=root_file)


def extract(zf: zipfile.ZipFile, members: Members, tmp: Path, limits: PackageLimits, who: Culprit) -> int:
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


def _extract_member(
    zf: zipfile.ZipFile, info: zipfile.ZipInfo, target: Path, limits: PackageLimits, budget: int, who: Culprit
) -> int:
    name = info.orig_filename
    written = 0
    with create_file(target) as out:
        for chunk in member_chunks(zf, info, who.member(name)):
            written += len(chunk)
            if written > info.file_size:
                raise who.error(
                    errors.ARCHIVE_BOMB,
                    f"member {name!r} decompresses past the {info.file_size} bytes "
                    "its header declares; the header lies about the size",
                    where=name,
                )
            if written > budget:
                raise who.error(
                    errors.ARCHIVE_BOMB,
                    f"unpacking stopped in member {name!r}: more than {limits.max_unpacked_bytes} bytes written in all",
                    where=name,
                )
            out.write(chunk)
    if written != info.file_size:
        raise who.error(
            errors.UNREADABLE,
            f"member {name!r} holds {written} bytes but its header declares {info.file_size}",
            where=name,
        )
    return written


def member_chunks(zf: zipfile.ZipFile, info: zipfile.ZipInfo, who: Culprit) -> Generator[bytes, None, None]:
    # zipfile stops reading at the declared size and then reports a CRC mismatch, so a header that understates the
    # size would look like mere corruption. Reading through a copy that allows some slack lets the caller *see*
    # the extra bytes and count them, which also holds should a zipfile version ever stop enforcing the size.
    probe = copy.copy(info)
    probe.file_size = info.file_size + CHUNK + 1
    try:
        with zf.open(probe) as src:
            while chunk := src.read(CHUNK):
                yield chunk
    except EOFError:
        raise who.error(errors.TRUNCATED, "the compressed data ends early; the archive was probably cut off") from None
    except zipfile.BadZipFile as exc:
        raise who.error(errors.UNREADABLE, f"corrupt member: {exc}") from None
    except UnicodeDecodeError:  # zipfile decodes the local header's name as UTF-8 when its flag says so
        raise who.error(
            errors.UNREADABLE, "corrupt member: its local header's file name is flagged UTF-8 but is not"
        ) from None
    except NotImplementedError as exc:
        raise who.error(errors.UNSUPPORTED_FORMAT, f"cannot be read: {exc}") from None
    except (zlib.error, lzma.LZMAError, OSError) as exc:  # bz2 reports bad data as OSError
        raise who.error(errors.UNREADABLE, f"corrupt compressed data: {exc}") from None
