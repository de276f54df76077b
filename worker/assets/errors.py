"""The one exception type an asset import raises, with a machine-readable reason code."""
from __future__ import annotations

from typing import Final, Optional

# Reason codes. Callers (the server's upload endpoint, the CLI) branch on these, so they are stable strings.
EMPTY: Final = "empty"
"""The asset holds no renderable triangles (point cloud, USD stage without visible meshes, ...)."""
UNSUPPORTED_FORMAT: Final = "unsupported_format"
"""The file extension is not one of the supported formats."""
NOT_FOUND: Final = "not_found"
"""The entry file (or a required, non-texture dependency such as a glTF buffer) does not exist."""
UNREADABLE: Final = "unreadable"
"""The file is corrupt, truncated, or cannot be parsed."""
NON_FINITE: Final = "non_finite"
"""A position (or a transform applied to it) is NaN or infinite."""
INDEX_OUT_OF_RANGE: Final = "index_out_of_range"
"""A face references a vertex that does not exist."""
INVALID_TOPOLOGY: Final = "invalid_topology"
"""Face counts and face indices disagree (USD faceVertexCounts vs faceVertexIndices)."""
OUTSIDE_REFERENCE: Final = "outside_reference"
"""A referenced file (layer, buffer, texture) resolves outside the asset root, symlinks included."""
TOO_LARGE: Final = "too_large"
"""The asset exceeds one of the :class:`~nbvh.worker.assets.limits.ImportLimits`."""

ALL_CODES: Final = frozenset({EMPTY, UNSUPPORTED_FORMAT, NOT_FOUND, UNREADABLE, NON_FINITE, INDEX_OUT_OF_RANGE,
                              INVALID_TOPOLOGY, OUTSIDE_REFERENCE, TOO_LARGE})


class AssetError(ValueError):
    """An asset could not be imported.

    ``code`` is one of the constants above; the message names the file and, where it applies, the mesh or prim
    path, so that it can be shown to whoever uploaded the asset without further context.
    """

    def __init__(self, code: str, message: str, *, source: Optional[str] = None, where: Optional[str] = None):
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

    def to_dict(self) -> dict[str, Optional[str]]:
        return {"code": self.code, "message": self.message, "source": self.source, "where": self.where}
