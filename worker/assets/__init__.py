"""nbvh.worker.assets: import 3D assets (glTF/GLB, OBJ, PLY, STL, USD/USDA/USDC/USDZ) as a flat TriangleScene.

    >>> from nbvh.worker.assets import load_asset
    >>> asset = load_asset("model.glb")
    >>> asset.scene.triangle_count, asset.report.to_dict()

Modules, one job each: ``loader`` (entry point, dispatch), ``trimesh_import`` / ``usd_import`` (format readers,
with ``gltf_header`` for GLB checks and image names, ``usd_stage``, ``usd_mesh`` and ``usd_materials`` for USD), ``triangulate``, ``normals``, ``mesh_part``
(intermediate form, welding), ``materials`` / ``textures`` (tables, image decoding), ``paths`` (asset-root
confinement), ``finalize`` (validation, instancing expansion), ``report``, ``limits``, ``errors``; ``package`` turns an
upload (one asset file, or a .zip and its root file) into a folder to import from, rejecting unsafe archives.
"""
from .errors import AssetError
from .limits import ImportLimits
from .loader import FORMATS, ImportedAsset, detect_format, load_asset
from .package import (PackageError, PackageLimits, UnpackedAsset, inspect_upload, sniff_asset,
                      unpack_upload)
from .report import ImportReport
from .scene import Material, Texture, TriangleScene

__all__ = ["AssetError", "FORMATS", "ImportLimits", "ImportReport", "ImportedAsset", "Material", "PackageError",
           "PackageLimits", "Texture", "TriangleScene", "UnpackedAsset", "detect_format", "inspect_upload",
           "load_asset", "sniff_asset", "unpack_upload"]
