"""nbvh.worker.intake: the safe intake of an uploaded asset, below the importer and free of its dependencies
(standard library only), so the server checks uploads without importing trimesh, usd-core or torch.

``upload`` is the entry point (:func:`inspect_upload` before a job is acknowledged, :func:`unpack_upload` in the
job); ``archive`` checks and extracts a .zip, ``sniff`` checks a file's content against its extension
(``signatures`` recognises what it is instead), ``files`` opens and creates files without following links,
``formats`` lists the accepted types, ``limits`` bounds an upload, ``culprit`` names the file or member at fault
and ``errors`` holds the reason codes shared with the importer. The rules are listed in ``docs/uploads.md``.
"""

from .errors import AssetError, PackageError
from .limits import PackageLimits
from .upload import UnpackedAsset, inspect_upload, sanitise_filename, sniff_asset, unpack_upload

__all__ = [
    "AssetError",
    "PackageError",
    "PackageLimits",
    "UnpackedAsset",
    "inspect_upload",
    "sanitise_filename",
    "sniff_asset",
    "unpack_upload",
]
