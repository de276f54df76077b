"""nbvh.worker.assets: import 3D assets (glTF/GLB, OBJ, PLY, STL, USD/USDA/USDC/USDZ) as a flat TriangleScene.

    >>> from nbvh.worker.assets import load_asset
    >>> asset = load_asset("model.glb")
    >>> asset.scene.triangle_count, asset.report.to_dict()

Modules, one job each: ``loader`` (entry point, dispatch), ``trimesh_import`` / ``ply_import`` / ``usd_import``
(format readers, with ``gltf_header`` for GLB checks and image names, ``gltf_extensions`` (and the ``gltf_*``
modules it uses) for what trimesh would misread, and ``usd_stage``, ``usd_variants``,
``usd_mesh`` and ``usd_materials`` for USD), ``triangulate``, ``normals``, ``mesh_part`` (intermediate form,
welding), ``materials`` / ``textures`` (tables, image decoding), ``paths`` (asset-root confinement), ``finalize``
(validation, instancing expansion), ``report``, ``limits`` (how much may be read), ``options`` (what is read:
variant selections). Raises :class:`AssetError`; its reason codes live with the upload intake
(:mod:`nbvh.worker.intake`), which sits below this package and turns an upload into a folder to import from.
"""

from nbvh.worker.intake.errors import AssetError
from nbvh.worker.intake.formats import FORMATS

from .limits import ImportLimits
from .loader import ImportedAsset, detect_format, load_asset
from .options import ImportOptions
from .report import ImportReport
from .scene import Material, Texture, TriangleScene

__all__ = [
    "FORMATS",
    "AssetError",
    "ImportLimits",
    "ImportOptions",
    "ImportReport",
    "ImportedAsset",
    "Material",
    "Texture",
    "TriangleScene",
    "detect_format",
    "load_asset",
]
