"""Recognising content by its first bytes, to say what a file is when it is not what its extension claims."""

from __future__ import annotations

from . import errors
from .culprit import Culprit
from .errors import PackageError

# (magic, description, is an asset type) for content that turns up under a wrong extension.
SIGNATURES: tuple[tuple[bytes, str, bool], ...] = (
    (b"\x89PNG\r\n\x1a\n", "a PNG image", False),
    (b"\xff\xd8\xff", "a JPEG image", False),
    (b"GIF87a", "a GIF image", False),
    (b"GIF89a", "a GIF image", False),
    (b"II*\x00", "a TIFF image", False),
    (b"MM\x00*", "a TIFF image", False),
    (b"v/1\x01", "an OpenEXR image", False),
    (b"%PDF-", "a PDF document", False),
    (b"\x1f\x8b", "a gzip archive", False),
    (b"PK\x03\x04", "a ZIP archive", False),
    (b"PK\x05\x06", "an empty ZIP archive", False),
    (b"7z\xbc\xaf\x27\x1c", "a 7-Zip archive", False),
    (b"Rar!\x1a\x07", "a RAR archive", False),
    (b"\x7fELF", "an ELF executable", False),
    (b"Kaydara FBX Binary", "an FBX file (not a supported format)", False),
    (b"glTF", "a binary glTF (GLB) file", True),
    (b"PXR-USDC", "a binary USD (USDC) file", True),
    (b"#usda", "a text USD (USDA) file", True),
    (b"ply\n", "a PLY file", True),
    (b"ply\r\n", "a PLY file", True),
)


def looks_text(head: bytes) -> bool:
    # Text formats may be in any 8-bit encoding, so "text" means no control bytes other than whitespace and ESC.
    return not any(b < 9 or (13 < b < 32 and b != 27) for b in head)


def describe(head: bytes) -> tuple[str, bool] | None:
    for magic, what, is_asset in SIGNATURES:
        if head.startswith(magic):
            return what, is_asset
    if head[:4] == b"RIFF" and head[8:12] == b"WEBP":
        return "a WebP image", False
    if looks_text(head):
        body = head.lstrip(b"\xef\xbb\xbf \t\r\n")
        return ("JSON text (a .gltf?)", True) if body.startswith(b"{") else ("text", False)
    return None


def mismatch(head: bytes, who: Culprit, expected: str) -> PackageError:
    found = describe(head)
    if found is None:
        return who.error(errors.UNREADABLE, f"not {expected}: unrecognised content starting {head[:8]!r}")
    what, is_asset = found
    if is_asset:
        return who.error(
            errors.UNREADABLE, f"the content is {what}, not {expected}; rename the file with the matching extension"
        )
    return who.error(errors.NOT_AN_ASSET, f"the content is {what}, not {expected}")
