"""Bounds on an upload, checked before anything is unpacked."""

from __future__ import annotations

from dataclasses import dataclass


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
        for name in (
            "max_upload_bytes",
            "max_unpacked_bytes",
            "max_files",
            "max_path_depth",
            "max_path_length",
            "ratio_grace_bytes",
        ):
            if int(getattr(self, name)) <= 0:
                raise ValueError(f"PackageLimits.{name} must be positive")
        if not self.max_compression_ratio >= 1.0:
            raise ValueError("PackageLimits.max_compression_ratio must be at least 1")
