"""UsdShade materials -> scene materials: UsdPreviewSurface ``diffuseColor`` as a constant, a UsdUVTexture, or a
UsdPrimvarReader (the albedo then comes from a mesh primvar such as displayColor); MaterialX surface shaders
(standard_surface, open_pbr_surface, gltf_pbr, UsdPreviewSurface as ND_ nodes) through usd_mtlx_network.py.

What cannot be evaluated (a procedural node, an MDL or OSL shader) falls back to the mesh's displayColor, or
where it has none to the material's constant colour, with a warning naming the material and the reason."""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import numpy as np
from pxr import Sdf, Usd, UsdShade

from .materials import FALLBACK_GREY, MaterialTable
from .paths import AssetRoot, package_file
from .report import WarningLog
from .textures import decode_image
from .usd_files import read_usd_file
from .usd_mtlx_network import SURFACES, Evaluated, TextureRef, UvTransform, evaluate_input, scalar_input

PREVIEW_DIFFUSE_DEFAULT = (0.18, 0.18, 0.18)
"""UsdPreviewSurface's specified default diffuseColor."""

# Shader code we cannot run but whose materials have a look elsewhere (displayColor, for Hydra's fallback).
# Other source types (Hydra's own glslfx) keep the plain grey fallback they always had.
_FALLBACK_SOURCES = frozenset({"mdl", "osl"})
_TEXTURE_IDS = ("UsdUVTexture", "ND_UsdUVTexture")
_PRIMVAR_READER_IDS = ("UsdPrimvarReader", "ND_UsdPrimvarReader")


@dataclass(frozen=True)
class SlotMaterial:
    """How one material slot (a mesh, or one of its materialBind GeomSubsets) gets its albedo."""

    material_id: int
    """Scene material to use."""
    color_primvar: str | None = None
    """When set, the albedo is this primvar (as vertex colours) times the material's base colour."""
    fallback_id: int | None = None
    """Scene material to use instead when the mesh lacks ``color_primvar``."""
    uv_primvar: str | None = None
    """The primvar the material's texture is sampled with (None: "st", else the first texCoord primvar)."""
    uv_transform: UvTransform | None = None
    """Applied to the mesh's texture coordinates for this texture (MaterialX uvtiling/uvoffset, place2d)."""


class UsdMaterialResolver:
    """Resolves and caches bound materials. Materials inside native instances are cached by their prototype
    prim, so a thousand instances of one asset share one scene material."""

    def __init__(self, table: MaterialTable, root: AssetRoot, log: WarningLog, source: str):
        self.table = table
        self.root = root
        self.log = log
        self.source = source
        self._cache: dict[str, SlotMaterial] = {}
        self.time = Usd.TimeCode.Default()

    def for_prim(self, prim: Usd.Prim) -> SlotMaterial:
        """The material bound to a mesh or GeomSubset (preview purpose, falling back to all-purpose bindings)."""
        material, _ = UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial(UsdShade.Tokens.preview)
        return self.resolve(material)

    def resolve(self, material: UsdShade.Material | None) -> SlotMaterial:
        if not material:
            # Unbound geometry shows its displayColor (Hydra's fallback); without one it is plain grey.
            return SlotMaterial(
                self.table.material(("<displayColor>",), "displayColor", (1.0, 1.0, 1.0)),
                color_primvar="displayColor",
                fallback_id=self.table.default_material(),
            )
        prim = material.GetPrim()
        key = str((prim.GetPrimInPrototype() if prim.IsInstanceProxy() else prim).GetPath())
        hit = self._cache.get(key)
        if hit is None:
            hit = self._cache[key] = self._build(material, key)
        return hit

    def _build(self, material: UsdShade.Material, key: str) -> SlotMaterial:
        name = material.GetPrim().GetName()
        shader = _surface_shader(material)
        if shader is None:
            other = _other_render_context(material)
            if other:
                return self._unevaluable(key, name, other, FALLBACK_GREY)
            self.log.warn(f"{self.source}: material {key} has no surface shader; using grey")
            return SlotMaterial(self.table.material(key, name, FALLBACK_GREY))
        shader_id = shader.GetShaderId() or ""
        surface = SURFACES.get(shader_id)
        if surface is not None:
            weight = scalar_input(shader, surface.weight, self.time) if surface.weight else None
            return self._from_input(
                shader.GetInput(surface.color), surface.default, key, name, 1.0 if weight is None else weight
            )
        kinds = _source_kinds(shader) & _FALLBACK_SOURCES
        if kinds:
            code = ", ".join(sorted(kinds))
            reason = f"its surface shader {shader.GetPath()} is {code} code, which cannot be evaluated"
            return self._unevaluable(key, name, reason, FALLBACK_GREY)
        input_name = "diffuseColor" if shader_id == "UsdPreviewSurface" else None
        if input_name is None:
            for candidate in ("diffuseColor", "base_color", "baseColor"):
                if shader.GetInput(candidate):
                    input_name = candidate
                    break
        if input_name is None:
            self.log.warn(
                f"{self.source}: material {key}: surface shader {shader_id or '(no id)'} has no base "
                f"colour input we understand; using grey"
            )
            return SlotMaterial(self.table.material(key, name, FALLBACK_GREY))
        default = PREVIEW_DIFFUSE_DEFAULT if input_name == "diffuseColor" else FALLBACK_GREY
        return self._from_input(shader.GetInput(input_name), default, key, name)

    def _from_input(
        self, inp: UsdShade.Input | None, default, key: str, name: str, weight: float = 1.0
    ) -> SlotMaterial:
        """The slot material for a base colour input; ``weight`` multiplies it (standard_surface ``base``)."""
        if not inp:
            return SlotMaterial(self.table.material(key, name, _scaled(default, weight)))
        literal = inp.Get(self.time)  # the value authored on the input itself, even when it is also connected
        constant = _rgb(literal) if literal is not None else None
        if inp.HasConnectedSource():
            produced = inp.GetValueProducingAttributes()
            if produced:
                attr = produced[0]
                if UsdShade.Output.IsOutput(attr):
                    src = UsdShade.Shader(attr.GetPrim())
                    src_id = src.GetShaderId() or ""
                    if src_id.startswith(_TEXTURE_IDS):
                        return self._textured(src, constant, key, name, weight)
                    if src_id.startswith(_PRIMVAR_READER_IDS):
                        return self._primvar_reader(src, constant, key, name, weight)
                    if src_id.startswith("ND_"):
                        return self._network(evaluate_input(inp, self.time), constant, default, key, name, weight)
                    self.log.warn(
                        f"{self.source}: material {key}: base colour comes from unsupported shader "
                        f"{src_id or src.GetPath()}; using its constant colour"
                    )
                else:
                    value = attr.Get(self.time)
                    if value is not None:
                        constant = _rgb(value)
        color = constant if constant is not None else default
        return SlotMaterial(self.table.material(key, name, _scaled(color, weight)))

    def _network(self, ev: Evaluated, literal, default, key: str, name: str, weight: float) -> SlotMaterial:
        """A MaterialX network reduced by usd_mtlx_network: constant, image, or the displayColor fallback."""
        fallback = literal if literal is not None else default
        if ev.reason:
            return self._unevaluable(key, name, ev.reason, _scaled(fallback, weight))
        if ev.legacy is not None:  # a UsdUVTexture / UsdPrimvarReader behind dot/convert nodes
            src_id = ev.legacy.GetShaderId() or ""
            if src_id.startswith(_TEXTURE_IDS):
                return self._textured(ev.legacy, literal, key, name, weight)
            return self._primvar_reader(ev.legacy, literal, key, name, weight)
        scale = _scaled(ev.scale, weight)
        if ev.texture is not None:
            return self._image(ev.texture, scale, literal, default, key, name)
        color = ev.constant if ev.constant is not None else fallback
        return SlotMaterial(self.table.material(key, name, tuple(c * s for c, s in zip(color, scale))))

    def _image(self, tex: TextureRef, scale, literal, default, key: str, name: str) -> SlotMaterial:
        """A MaterialX image / tiledimage node. Where the file is lost the material keeps the input's own
        colour, else the node's ``default``, else the shader's default base colour."""
        lost = literal if literal is not None else tex.default if tex.default is not None else default
        if tex.color_space_note:
            self.log.warn(f"{self.source}: material {key}: texture {tex.asset.path!r}: {tex.color_space_note}")
        return self._texture(
            tex.asset,
            tex.anchor,
            tex.shader,
            color_space=tex.color_space,
            wrap=tex.wrap,
            scale=scale,
            fallback=tuple(c * s for c, s in zip(lost, scale)),
            key=key,
            name=name,
            uv_name=tex.uv_primvar,
            uv_transform=None if tex.uv_transform == (1.0, 1.0, 0.0, 0.0) else tex.uv_transform,
        )

    def _unevaluable(self, key: str, name: str, reason: str, constant) -> SlotMaterial:
        """The fallback for a base colour we cannot evaluate: displayColor where the mesh has one (what Hydra
        shows for an unrenderable material), else ``constant``."""
        self.log.warn(
            f"{self.source}: material {key}: {reason}; using displayColor where the mesh has one, "
            f"else the constant colour {tuple(round(float(c), 4) for c in constant)}"
        )
        return SlotMaterial(
            self.table.material((key, "primvar", "displayColor"), name, (1.0, 1.0, 1.0)),
            color_primvar="displayColor",
            fallback_id=self.table.material((key, "fallback"), name, constant),
        )

    def _primvar_reader(
        self, reader: UsdShade.Shader, constant, key: str, name: str, weight: float = 1.0
    ) -> SlotMaterial:
        varname = _string_input(reader, "varname", self.time)
        fallback_value = _input_value(reader, "fallback", self.time)
        fallback = (
            _rgb(fallback_value)
            if fallback_value is not None
            else (constant if constant is not None else FALLBACK_GREY)
        )
        fallback_id = self.table.material((key, "fallback"), name, _scaled(fallback, weight))
        if not varname:
            return SlotMaterial(fallback_id)
        return SlotMaterial(
            self.table.material((key, "primvar", varname), name, _scaled((1.0, 1.0, 1.0), weight)),
            color_primvar=varname,
            fallback_id=fallback_id,
        )

    def _textured(self, tex: UsdShade.Shader, constant, key: str, name: str, weight: float = 1.0) -> SlotMaterial:
        fallback = _scaled(constant if constant is not None else FALLBACK_GREY, weight)
        # None when the st input is unconnected; the mesh then uses "st" or its first texCoord primvar
        # (DCC exports often leave st unconnected and name the set "map1" / "UVMap").
        uv_name = _uv_primvar(tex, self.time)
        asset, anchor = _asset_input(tex, "file", self.time)
        if asset is None or not asset.path:
            self.log.warn(
                f"{self.source}: material {key}: texture shader {tex.GetPath()} has no file; using its constant colour"
            )
            return SlotMaterial(self.table.material(key, name, fallback))
        color_space = {"sRGB": "srgb", "raw": "raw"}.get(str(_input_value(tex, "sourceColorSpace", self.time)), "auto")
        wrap = "clamp" if str(_input_value(tex, "wrapS", self.time)) == "clamp" else "repeat"
        scale_value = _input_value(tex, "scale", self.time)
        scale = _scaled(_rgb(scale_value) if scale_value is not None else (1.0, 1.0, 1.0), weight)
        return self._texture(
            asset,
            anchor,
            str(tex.GetPath()),
            color_space=color_space,
            wrap=wrap,
            scale=scale,
            fallback=fallback,
            key=key,
            name=name,
            uv_name=uv_name,
        )

    def _texture(
        self,
        asset: Sdf.AssetPath,
        anchor: Sdf.Layer | None,
        shader_path: str,
        *,
        color_space: str,
        wrap: str,
        scale,
        fallback,
        key: str,
        name: str,
        uv_name: str | None,
        uv_transform: UvTransform | None = None,
    ) -> SlotMaterial:
        """The one texture rule (MaterialTable.texture) for an image file named by a shader input."""
        referrer = f"{self.source} ({shader_path}.inputs:file)"
        anchored = anchor.ComputeAbsolutePath(asset.path) if anchor is not None else asset.path
        self.root.check(anchored, referrer=referrer, what="texture")
        resolved = asset.resolvedPath or ""
        if resolved:
            self.root.check(resolved, referrer=referrer, what="texture")
        label = self._label(resolved or anchored)
        if "<UDIM>" in asset.path.upper():
            self.table.missing(label, "UDIM texture sets are not supported")
            return SlotMaterial(self.table.material(key, name, fallback))
        tid = self.table.texture(
            (resolved or anchored, color_space), label, lambda: self._decode(resolved, label, color_space), wrap=wrap
        )
        if tid is None:
            return SlotMaterial(self.table.material(key, name, fallback))
        return SlotMaterial(self.table.material(key, name, scale, tid), uv_primvar=uv_name, uv_transform=uv_transform)

    def _decode(self, resolved: str, label: str, color_space: str) -> np.ndarray:
        if not resolved:
            raise FileNotFoundError(label)
        data = read_usd_file(self.root, resolved, label=label, referrer=self.source, what="texture")
        return decode_image(data, name=label, color_space=color_space, limits=self.table.limits)

    def _label(self, path: str) -> str:
        """The texture's path relative to the asset root (package members keep their ``[member]`` suffix)."""
        outer = package_file(path)
        try:
            rel = os.path.relpath(os.path.realpath(outer), self.root.path)
        except ValueError:
            rel = outer
        return rel + path[len(outer) :]


def _surface_shader(material: UsdShade.Material) -> UsdShade.Shader | None:
    for context in ("", "mtlx"):  # universal render context first, then MaterialX
        found = material.ComputeSurfaceSource(context)
        shader = found[0] if isinstance(found, tuple) else found
        if shader and shader.GetPrim().IsValid():
            return shader
    return None


def _other_render_context(material: UsdShade.Material) -> str | None:
    """Why a material without a universal or MaterialX surface still has a look: an MDL, OSL or renderer
    specific surface output (``outputs:mdl:surface`` ...), which we cannot evaluate; None when it has none."""
    for output in material.GetSurfaceOutputs():
        if output.HasConnectedSource():
            context = output.GetBaseName().rpartition(":")[0] or "universal"
            return f"its only surface shader is for the {context!r} render context, which cannot be evaluated"
    return None


def _source_kinds(shader: UsdShade.Shader) -> set[str]:
    """The source types (mdl, osl, glslfx ...) of a shader implemented by source asset or code."""
    if shader.GetImplementationSource() not in (UsdShade.Tokens.sourceAsset, UsdShade.Tokens.sourceCode):
        return set()
    return {str(kind).lower() for kind in shader.GetSourceTypes()}


def _scaled(color, weight: float) -> tuple[float, float, float]:
    c = _rgb(color)
    return (c[0] * weight, c[1] * weight, c[2] * weight)


def _input_value(shader: UsdShade.Shader, name: str, time: Usd.TimeCode) -> Any:
    """An input's value, following connections to interface inputs / upstream constants; None when unset."""
    inp = shader.GetInput(name)
    if not inp:
        return None
    for attr in inp.GetValueProducingAttributes():
        if not UsdShade.Output.IsOutput(attr):
            value = attr.Get(time)
            if value is not None:
                return value
    return inp.Get(time)


def _string_input(shader: UsdShade.Shader, name: str, time: Usd.TimeCode) -> str | None:
    value = _input_value(shader, name, time)
    return str(value) if value not in (None, "") else None


def _asset_input(
    shader: UsdShade.Shader, name: str, time: Usd.TimeCode
) -> tuple[Sdf.AssetPath | None, Sdf.Layer | None]:
    """An asset-valued input and the layer that authored it (relative paths are anchored to that layer)."""
    inp = shader.GetInput(name)
    if not inp:
        return None, None
    attrs = [a for a in inp.GetValueProducingAttributes() if not UsdShade.Output.IsOutput(a)] or [inp.GetAttr()]
    for attr in attrs:
        value = attr.Get(time)
        if isinstance(value, Sdf.AssetPath):
            stack = attr.GetPropertyStack(time)
            return value, (stack[0].layer if stack else None)
    return None, None


def _uv_primvar(tex: UsdShade.Shader, time: Usd.TimeCode) -> str | None:
    """The primvar name read by the UsdPrimvarReader feeding the texture's ``st`` input."""
    inp = tex.GetInput("st")
    if not inp:
        return None
    for attr in inp.GetValueProducingAttributes():
        if UsdShade.Output.IsOutput(attr):
            reader = UsdShade.Shader(attr.GetPrim())
            if (reader.GetShaderId() or "").startswith("UsdPrimvarReader"):
                return _string_input(reader, "varname", time)
    return None


def _rgb(value: Any) -> tuple[float, float, float]:
    try:
        a = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        # Not numbers: a value of a type usd-core does not know (``color6f``, found by fuzzing) reads as
        # UnregisteredValue. Treated like a too-short colour: the fallback grey.
        return FALLBACK_GREY
    if a.size == 1:
        return (float(a[0]),) * 3
    return (float(a[0]), float(a[1]), float(a[2])) if a.size >= 3 else FALLBACK_GREY
