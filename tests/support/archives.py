"""Zip builders for uploads that lie: members written with :mod:`zipfile` (crafted ``ZipInfo`` entries for links
and other special files), then patched byte by byte with :mod:`struct` where zipfile refuses to write the lie."""

from __future__ import annotations

import io
import re
import struct
import warnings
import zipfile

Member = tuple[str | zipfile.ZipInfo, bytes]


def zip_bytes(members: list[Member], compression: int = zipfile.ZIP_DEFLATED) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression) as zf, warnings.catch_warnings():
        warnings.simplefilter("ignore")  # zipfile warns about the duplicate names some cases write on purpose
        for name, data in members:
            zf.writestr(name, data)
    return buf.getvalue()


def member(name: str, mode: int, data: bytes = b"") -> Member:
    """A member whose Unix mode (``external_attr``) is ``mode``: a symlink, a FIFO, ..."""
    info = zipfile.ZipInfo(name)
    info.create_system = 3  # Unix, so external_attr carries a mode
    info.external_attr = mode << 16
    return info, data


def central_headers(data: bytes) -> list[int]:
    """Offsets of the central-directory records, in member order (test data never contains the signature)."""
    return [m.start() for m in re.finditer(b"PK\x01\x02", data)]


def patch(data: bytes, at: int, fmt: str, value: int) -> bytes:
    return data[:at] + struct.pack(fmt, value) + data[at + struct.calcsize(fmt) :]


def patch_member(
    data: bytes, index: int, *, local: tuple[int, str] | None = None, central: tuple[int, str] | None = None, value: int
) -> bytes:
    """Overwrite one field of member ``index`` in its local header (offset from 'PK\\3\\4') and/or its central
    record (offset from 'PK\\1\\2')."""
    info = zipfile.ZipFile(io.BytesIO(data)).infolist()[index]
    if local:
        data = patch(data, info.header_offset + local[0], local[1], value)
    if central:
        data = patch(data, central_headers(data)[index] + central[0], central[1], value)
    return data


def with_uncompressed_size(data: bytes, index: int, size: int) -> bytes:
    """Member ``index``'s declared uncompressed size, in both headers, set to ``size`` (the data unchanged)."""
    return patch_member(data, index, local=(22, "<I"), central=(24, "<I"), value=size)
