"""The scene's material and texture tables, shared by all importers, with de-duplication and fallbacks."""

from __future__ import annotations

from collections.abc import Callable, Hashable

import numpy as np

from nbvh.worker.intake import errors
from nbvh.worker.intake.errors import AssetError

from .limits import ImportLimits
from .report import WarningLog
from .scene import Material, Texture

FALLBACK_GREY = (0.8, 0.8, 0.8)
"""Albedo of geometry with no material, and of a textured material whose texture is missing and that has no
constant colour of its own."""


class MaterialTable:
    """Accumulates :class:`Material` and :class:`Texture` entries while an importer walks the asset.

    Keys are importer-chosen (a material prim path, a trimesh material object id ...) so that the same source
    material or image referenced many times ends up once in the scene.
    """

    def __init__(self, limits: ImportLimits, log: WarningLog):
        self.materials: list[Material] = []
        self.textures: list[Texture] = []
        self.missing_textures: list[str] = []
        self.limits = limits
        self._log = log
        self._material_keys: dict[Hashable, int] = {}
        self._texture_keys: dict[Hashable, int | None] = {}
        self._untextured: dict[int, int] = {}
        self._texture_pixels = 0

    def material(self, key: Hashable, name: str, base_color, texture: int | None = None) -> int:
        """Index of the material for ``key``, adding it on first use."""
        full_key = (key, texture)
        found = self._material_keys.get(full_key)
        if found is not None:
            return found
        color = np.asarray(base_color, dtype=np.float32).reshape(-1)[:3]
        if color.shape != (3,) or not np.isfinite(color).all():
            self._log.warn(f"material {name!r}: invalid base colour {base_color!r}, using grey")
            color = np.asarray(FALLBACK_GREY, np.float32)
        self.materials.append(Material(name=name, base_color=color.copy(), texture=texture))
        idx = len(self.materials) - 1
        self._material_keys[full_key] = idx
        return idx

    def default_material(self) -> int:
        """The 0.8-grey material used for geometry without any material."""
        return self.material(("<default>",), "default", FALLBACK_GREY)

    def texture(self, key: Hashable, name: str, decode: Callable[[], np.ndarray], wrap: str = "repeat") -> int | None:
        """Index of the texture for ``key``, decoding it on first use; None when it is missing or undecodable.

        ``decode`` returns (H, W, 3) float32 linear RGB. The one rule for textures: one that cannot be used --
        missing (FileNotFoundError), undecodable (AssetError "unreadable"), or over a limit (AssetError
        "too_large": its pixels, the file's bytes, or the scene's total texture pixels) -- becomes a warning
        naming it and why, plus an entry in :attr:`missing_textures`, and its material keeps its constant
        colour: a lost texture degrades the albedo, not the geometry. A reference outside the asset root
        (``outside_reference``) is a refusal, not a loss, and propagates.
        """
        if key in self._texture_keys:
            return self._texture_keys[key]
        try:
            pixels = decode()
        except FileNotFoundError:
            self.missing(name, "file not found")
            self._texture_keys[key] = None
            return None
        except AssetError as exc:
            if exc.code not in (errors.UNREADABLE, errors.TOO_LARGE):
                raise
            self.missing(name, exc.message)
            self._texture_keys[key] = None
            return None
        h, w = pixels.shape[:2]
        if self._texture_pixels + h * w > self.limits.max_total_texture_pixels:
            self.missing(
                name,
                f"its {w}x{h} pixels would take the scene's textures past the limit of "
                f"{self.limits.max_total_texture_pixels} pixels in all",
            )
            self._texture_keys[key] = None
            return None
        self._texture_pixels += h * w
        self.textures.append(Texture(name=name, pixels=pixels, wrap=wrap if wrap in ("repeat", "clamp") else "repeat"))
        idx = len(self.textures) - 1
        self._texture_keys[key] = idx
        return idx

    def missing(self, name: str, why: str) -> None:
        """Record a texture that could not be used (the caller falls back to a constant colour)."""
        if name not in self.missing_textures:
            self.missing_textures.append(name)
        self._log.warn(f"texture {name!r} is not used ({why}); using the material's constant colour")

    def untextured(self, material_id: int) -> int:
        """The same material without its texture: for meshes that have no texture coordinates to sample it."""
        m = self.materials[material_id]
        if m.texture is None:
            return material_id
        if material_id not in self._untextured:
            self._untextured[material_id] = self.material(("<untextured>", material_id), m.name, m.base_color)
        return self._untextured[material_id]
