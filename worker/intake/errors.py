"""The exception type of a refused upload or asset import, with a machine-readable reason code: shared by the
upload intake (this package) and the importer (:mod:`nbvh.worker.assets`), which sits above it."""

from __future__ import annotations

from typing import Final

# Reason codes. Callers (the server's upload endpoint, the CLI) branch on these, so they are stable strings.
EMPTY: Final = "empty"
"""The asset holds no renderable triangles (point cloud, USD stage without visible meshes, ...), or an upload is
an empty file or an archive without files."""
UNSUPPORTED_FORMAT: Final = "unsupported_format"
"""The file extension is not one of the supported formats (or an archive member uses a compression method that
cannot be read)."""
NOT_FOUND: Final = "not_found"
"""The entry file (or a required, non-texture dependency such as a glTF buffer) does not exist."""
UNREADABLE: Final = "unreadable"
"""The file is corrupt, truncated, or cannot be parsed."""
UNSUPPORTED_FEATURE: Final = "unsupported_feature"
"""The file needs a feature the importer cannot read: a glTF extension listed in ``extensionsRequired`` that is not
supported (the message names it), or one whose decoder is not installed."""
NON_FINITE: Final = "non_finite"
"""A position (or a transform applied to it) is NaN or infinite."""
COORDINATE_RANGE: Final = "coordinate_range"
"""A position's magnitude is too large for float32 ray arithmetic (squared distances overflow), e.g. 1e30."""
DEGENERATE: Final = "degenerate"
"""Every triangle has zero area, or every vertex lies at one point: there is no surface to learn."""
INDEX_OUT_OF_RANGE: Final = "index_out_of_range"
"""A face references a vertex that does not exist."""
INVALID_TOPOLOGY: Final = "invalid_topology"
"""Face counts and face indices disagree (USD faceVertexCounts vs faceVertexIndices)."""
OUTSIDE_REFERENCE: Final = "outside_reference"
"""A referenced file (layer, buffer, texture) resolves outside the asset root, symlinks included."""
UNKNOWN_VARIANT: Final = "unknown_variant"
"""A requested variant selection names a variant set, variant or prim the asset does not have (or the format has
no variants)."""
TOO_LARGE: Final = "too_large"
"""The asset exceeds one of the :class:`~nbvh.worker.assets.limits.ImportLimits`, or an upload exceeds
``PackageLimits.max_upload_bytes`` / declares more than ``max_unpacked_bytes`` uncompressed."""

# Upload intake (nbvh.worker.intake): what can be wrong with an uploaded file or .zip before any import.
NOT_AN_ASSET: Final = "not_an_asset"
"""The content is recognisably something else (an image, a document, an archive) or the chosen root file is not
an asset type, or a .zip holds no asset file at all."""
TRUNCATED: Final = "truncated"
"""The upload ends early: a GLB or USDC shorter than its header says, a .zip without its end-of-archive record,
compressed data that stops before its end marker."""
UNSAFE_ARCHIVE: Final = "unsafe_archive"
"""An archive member would land outside the unpack folder (``..``, absolute path, drive letter), is a symlink or
another non-regular file, is named twice, or is both a file and a folder."""
ARCHIVE_BOMB: Final = "archive_bomb"
"""An archive inflates suspiciously: compression ratio over the limit, members sharing compressed data, or a member
that decompresses past the size its header declares."""
TOO_MANY_FILES: Final = "too_many_files"
"""An archive has more members than the upload limits allow."""
PATH_TOO_LONG: Final = "path_too_long"
"""An archive member's path is nested too deep, is too long, or has a component longer than a file name can be."""
ENCRYPTED: Final = "encrypted"
"""An archive member is encrypted; uploads must be readable without a password."""
ROOT_FILE_MISSING: Final = "root_file_missing"
"""The root file named for a .zip upload is not in the archive (or a root file was named for a single-file upload)."""
ROOT_FILE_AMBIGUOUS: Final = "root_file_ambiguous"
"""A .zip holds several asset files and no root file was named to say which one to import."""

ALL_CODES: Final = frozenset(
    {
        EMPTY,
        COORDINATE_RANGE,
        DEGENERATE,
        UNSUPPORTED_FORMAT,
        NOT_FOUND,
        UNREADABLE,
        UNSUPPORTED_FEATURE,
        NON_FINITE,
        INDEX_OUT_OF_RANGE,
        INVALID_TOPOLOGY,
        OUTSIDE_REFERENCE,
        TOO_LARGE,
        UNKNOWN_VARIANT,
        NOT_AN_ASSET,
        TRUNCATED,
        UNSAFE_ARCHIVE,
        ARCHIVE_BOMB,
        TOO_MANY_FILES,
        PATH_TOO_LONG,
        ENCRYPTED,
        ROOT_FILE_MISSING,
        ROOT_FILE_AMBIGUOUS,
    }
)


class AssetError(ValueError):
    """An asset could not be imported.

    ``code`` is one of the constants above; the message names the file and, where it applies, the mesh or prim
    path, so that it can be shown to whoever uploaded the asset without further context.
    """

    def __init__(self, code: str, message: str, *, source: str | None = None, where: str | None = None):
        if code not in ALL_CODES:  # a typo here would silently break callers that branch on the code
            raise ValueError(f"unknown AssetError code {code!r}")
        super().__init__(message)
        self.code = code
        self.message = message
        self.source = source
        """The file being imported (or the dependency at fault)."""
        self.where = where
        """The mesh name / prim path at fault, when there is one."""

    def __str__(self) -> str:
        return f"[{self.code}] {self.message}"

    def to_dict(self) -> dict[str, str | None]:
        return {"code": self.code, "message": self.message, "source": self.source, "where": self.where}


class PackageError(AssetError):
    """An upload was rejected before import. ``code`` is one of the constants above; ``source`` is the uploaded
    file's name and ``where`` the archive member at fault, when there is one."""
