"""Evaluating a MaterialX shading network, as UsdShade prims, down to a base colour the scene can hold.

The scene's albedo is ``constant * texture(uv)`` (scene.Material), so a network is reduced to one of: a constant;
an ``image`` / ``tiledimage`` node (its file, colour space, address mode, texture coordinate set and a 2D affine
uv transform from ``uvtiling``/``uvoffset``/``place2d``) times a constant; or a reason it cannot be reduced (a
procedural node such as ``noise3d``, a rotated ``place2d``, two textures multiplied). The prims come either from
a .mtlx document (materialx_layer.py) or straight from USD, as Houdini and Maya write MaterialX: shaders whose
``info:id`` is a MaterialX node definition (``ND_image_color3`` ...), connected through NodeGraph outputs and
interface inputs, which ``GetValueProducingAttributes`` follows for us.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from pxr import Sdf, Usd, UsdShade

RGB = tuple[float, float, float]
UvTransform = tuple[float, float, float, float]
"""(scale_u, scale_v, offset_u, offset_v): the texture is sampled at ``uv * scale + offset``."""

IDENTITY: UvTransform = (1.0, 1.0, 0.0, 0.0)
MAX_DEPTH = 32
"""Nodes followed upstream from one input; deeper chains are treated as procedural."""


@dataclass(frozen=True)
class SurfaceInputs:
    """Where a MaterialX surface shader keeps its base colour, and the node definition's defaults."""

    color: str
    default: RGB
    weight: str | None = None
    """A scalar that multiplies the base colour into the diffuse albedo (standard_surface ``base``)."""


# Defaults as in MaterialX 1.39's node definitions (libraries/bxdf, pbrlib): base weights default to 1.
SURFACES: dict[str, SurfaceInputs] = {
    "ND_standard_surface_surfaceshader": SurfaceInputs("base_color", (0.8, 0.8, 0.8), "base"),
    "ND_open_pbr_surface_surfaceshader": SurfaceInputs("base_color", (0.8, 0.8, 0.8), "base_weight"),
    "ND_gltf_pbr_surfaceshader": SurfaceInputs("base_color", (1.0, 1.0, 1.0)),
    "ND_UsdPreviewSurface_surfaceshader": SurfaceInputs("diffuseColor", (0.18, 0.18, 0.18)),
}

# MaterialX colour space names -> textures.decode_image modes. An untagged image is in the document's working
# space, lin_rec709 by default: no transform (unlike UsdUVTexture's "auto", where 8-bit means sRGB).
_SRGB = {"srgb_texture", "srgb", "srgb_rec709", "g22_rec709"}
_LINEAR = {"", "lin_rec709", "lin_srgb", "raw", "linear", "scene_linear", "srgb_linear", "lin_rec709_scene"}


@dataclass(frozen=True)
class TextureRef:
    """An image node the base colour samples."""

    shader: str
    """The image shader's prim path, for messages."""
    asset: Sdf.AssetPath
    anchor: Sdf.Layer | None
    """The layer that authored ``asset`` (relative paths are anchored to it)."""
    color_space: str
    """"srgb" or "raw" (see textures.decode_image)."""
    color_space_note: str | None
    """Set when the authored colour space is not one we decode exactly."""
    wrap: str
    uv_primvar: str | None
    uv_transform: UvTransform
    default: RGB | None
    """The node's ``default`` colour, when authored: what MaterialX shows where the file cannot be read."""


@dataclass(frozen=True)
class Evaluated:
    """A base colour network reduced: ``scale * texture`` when ``texture`` is set, else ``scale * constant``;
    ``reason`` says why it could not be reduced, and then nothing else holds."""

    scale: RGB = (1.0, 1.0, 1.0)
    constant: RGB | None = None
    texture: TextureRef | None = None
    legacy: UsdShade.Shader | None = None
    """A UsdUVTexture / UsdPrimvarReader (or their ND_ forms): left to the UsdPreviewSurface resolver."""
    reason: str | None = None


def map_color_space(name: str) -> tuple[str, str | None]:
    """(decode mode, note) for a MaterialX / USD colour space name; the note is set for an approximation."""
    key = name.strip().lower().replace(" ", "_").replace("-", "_")
    if key in _SRGB:
        return "srgb", None if key != "g22_rec709" else f"colour space {name!r} read as sRGB"
    if key in _LINEAR:
        return "raw", None
    return "raw", f"colour space {name!r} is not supported; texels read as linear"


def evaluate_input(inp: UsdShade.Input | None, time: Usd.TimeCode, depth: int = 0) -> Evaluated:
    """Reduce the network feeding ``inp`` (an unconnected input is its own constant, or nothing)."""
    if not inp:
        return Evaluated()
    for attr in inp.GetValueProducingAttributes():
        if UsdShade.Output.IsOutput(attr):
            return _node(UsdShade.Shader(attr.GetPrim()), time, depth)
        value = attr.Get(time)
        if value is not None:
            return Evaluated(constant=rgb(value))
    value = inp.Get(time)
    return Evaluated(constant=rgb(value) if value is not None else None)


def _node(shader: UsdShade.Shader, time: Usd.TimeCode, depth: int) -> Evaluated:
    node_id = shader.GetShaderId() or ""
    where = f"{node_id or 'a shader without info:id'} ({shader.GetPath()})"
    if depth > MAX_DEPTH:
        return Evaluated(reason=f"base colour network deeper than {MAX_DEPTH} nodes at {where}")
    if node_id.startswith(("UsdUVTexture", "ND_UsdUVTexture", "UsdPrimvarReader", "ND_UsdPrimvarReader")):
        return Evaluated(legacy=shader)
    category = _category(node_id)
    if category in ("image", "tiledimage") and node_id.endswith(("_color3", "_color4", "_vector3", "_float")):
        return _image(shader, category, time, depth)
    if category == "constant":
        return evaluate_input(shader.GetInput("value"), time, depth + 1)
    if category in ("dot", "convert"):
        return evaluate_input(shader.GetInput("in"), time, depth + 1)
    if category == "multiply":
        return _multiply(shader, where, time, depth)
    if shader.GetImplementationSource() in (UsdShade.Tokens.sourceAsset, UsdShade.Tokens.sourceCode):
        kinds = ", ".join(shader.GetSourceTypes()) or "unknown"
        return Evaluated(
            reason=f"base colour comes from a {kinds} shader ({shader.GetPath()}), which cannot be evaluated"
        )
    return Evaluated(reason=f"base colour comes from procedural node {where}, which cannot be evaluated")


def _multiply(shader: UsdShade.Shader, where: str, time: Usd.TimeCode, depth: int) -> Evaluated:
    a = evaluate_input(shader.GetInput("in1"), time, depth + 1)
    b = evaluate_input(shader.GetInput("in2"), time, depth + 1)
    for x in (a, b):
        if x.reason or x.legacy:
            return x if x.reason else Evaluated(reason=f"a UsdUVTexture multiplied at {where} is not supported")
    if a.texture and b.texture:
        return Evaluated(reason=f"two textures multiplied at {where} cannot be held as one texture")
    tex, other = (a, b) if a.texture else (b, a)
    factor = _mul(other.scale, other.constant if other.constant is not None else (1.0, 1.0, 1.0))
    if tex.texture:
        return replace(tex, scale=_mul(tex.scale, factor))
    base = tex.constant if tex.constant is not None else (0.0, 0.0, 0.0)  # an unset in1/in2 defaults to 0
    return Evaluated(constant=_mul(_mul(tex.scale, base), factor))


def _image(shader: UsdShade.Shader, category: str, time: Usd.TimeCode, depth: int) -> Evaluated:
    path = str(shader.GetPath())
    file_attr = _producing_attr(shader.GetInput("file"), time)
    value = file_attr.Get(time) if file_attr is not None else None
    if not isinstance(value, Sdf.AssetPath) or not value.path:
        default = _value(shader, "default", time)
        return Evaluated(constant=rgb(default) if default is not None else (0.0, 0.0, 0.0))
    stack = file_attr.GetPropertyStack(time) if file_attr is not None else []
    space, note = map_color_space(str(file_attr.GetColorSpace() or "") if file_attr is not None else "")
    uv = texcoord(shader.GetInput("texcoord"), time, depth + 1)
    if isinstance(uv, str):
        return Evaluated(reason=uv)
    primvar, xf = uv
    if category == "tiledimage":
        tiling = _vec2(_value(shader, "uvtiling", time), (1.0, 1.0))
        offset = _vec2(_value(shader, "uvoffset", time), (0.0, 0.0))
        image_size = _vec2(_value(shader, "realworldimagesize", time), (1.0, 1.0))
        tile_size = _vec2(_value(shader, "realworldtilesize", time), (1.0, 1.0))
        # MaterialX's NG_tiledimage: ((uv * uvtiling) - uvoffset) / realworldimagesize * realworldtilesize.
        k = [tile_size[i] / image_size[i] if image_size[i] else 1.0 for i in (0, 1)]
        xf = compose(xf, (tiling[0] * k[0], tiling[1] * k[1], -offset[0] * k[0], -offset[1] * k[1]))
    mode = str(_value(shader, "uaddressmode", time) or "periodic")
    authored = shader.GetInput("default")
    default = _value(shader, "default", time) if authored and authored.GetAttr().HasAuthoredValue() else None
    return Evaluated(
        texture=TextureRef(
            shader=path,
            asset=value,
            anchor=stack[0].layer if stack else None,
            color_space=space,
            color_space_note=note,
            wrap="clamp" if mode in ("clamp", "constant") else "repeat",
            uv_primvar=primvar,
            uv_transform=xf,
            default=rgb(default) if default is not None else None,
        )
    )


def texcoord(inp: UsdShade.Input | None, time: Usd.TimeCode, depth: int = 0) -> tuple[str | None, UvTransform] | str:
    """(primvar name or None for the default set, uv transform) feeding an image's ``texcoord``, or a reason."""
    if not inp:
        return None, IDENTITY
    source = next((a for a in inp.GetValueProducingAttributes() if UsdShade.Output.IsOutput(a)), None)
    if source is None:
        return None, IDENTITY  # unconnected: MaterialX's defaultgeomprop UV0, the first texture coordinate set
    shader = UsdShade.Shader(source.GetPrim())
    node_id = shader.GetShaderId() or ""
    category = _category(node_id)
    if depth > MAX_DEPTH:
        return f"texture coordinate network deeper than {MAX_DEPTH} nodes at {shader.GetPath()}"
    if category == "texcoord":
        index = int(_value(shader, "index", time) or 0)
        return (None if index == 0 else f"st{index}"), IDENTITY  # set 0 is USD's "st"
    if category == "geompropvalue":
        return (str(_value(shader, "geomprop", time) or "") or None), IDENTITY
    if node_id.startswith(("UsdPrimvarReader", "ND_UsdPrimvarReader")):
        return (str(_value(shader, "varname", time) or "") or None), IDENTITY
    if category == "place2d":
        inner = texcoord(shader.GetInput("texcoord"), time, depth + 1)
        if isinstance(inner, str):
            return inner
        if float(_value(shader, "rotate", time) or 0.0) != 0.0:
            return f"a rotated place2d ({shader.GetPath()}) cannot be applied to texture coordinates"
        pivot = _vec2(_value(shader, "pivot", time), (0.0, 0.0))
        scale = _vec2(_value(shader, "scale", time), (1.0, 1.0))
        offset = _vec2(_value(shader, "offset", time), (0.0, 0.0))
        if 0.0 in scale:
            return f"place2d ({shader.GetPath()}) scales texture coordinates by zero"
        s = (1.0 / scale[0], 1.0 / scale[1])
        # MaterialX's NG_place2d without rotation: order 0 (SRT) is (uv - pivot) / scale - offset + pivot, order 1
        # (TRS) is (uv - pivot - offset) / scale + pivot.
        order = int(_value(shader, "operationorder", time) or 0)
        shift = offset if order else (offset[0] * scale[0], offset[1] * scale[1])
        o = tuple(pivot[i] - (pivot[i] + shift[i]) * s[i] for i in (0, 1))
        return inner[0], compose(inner[1], (s[0], s[1], o[0], o[1]))
    what = node_id or "a shader without info:id"
    return f"texture coordinates come from {what} ({shader.GetPath()}), which is not supported"


def compose(first: UvTransform, then: UvTransform) -> UvTransform:
    """The transform applying ``first`` and then ``then``."""
    return (
        first[0] * then[0],
        first[1] * then[1],
        first[2] * then[0] + then[2],
        first[3] * then[1] + then[3],
    )


def scalar_input(shader: UsdShade.Shader, name: str, time: Usd.TimeCode) -> float | None:
    """A float input's constant value (following interface connections); None when unset or computed."""
    value = _value(shader, name, time)
    try:
        return float(value) if value is not None else None
    except (TypeError, ValueError):
        return None


def rgb(value: Any) -> RGB:
    a = np.asarray(value, dtype=np.float64).reshape(-1)
    if a.size == 1:
        return (float(a[0]),) * 3
    return (float(a[0]), float(a[1]), float(a[2])) if a.size >= 3 else (0.8, 0.8, 0.8)


def _mul(a: RGB, b: RGB) -> RGB:
    return (a[0] * b[0], a[1] * b[1], a[2] * b[2])


def _category(node_id: str) -> str:
    """``ND_tiledimage_color3`` -> ``tiledimage``: node definition names are ND_<category>_<types>."""
    if not node_id.startswith("ND_"):
        return ""
    rest = node_id[3:]
    for category in ("tiledimage", "image", "texcoord", "geompropvalue", "place2d", "constant", "dot", "convert"):
        if rest.startswith(category + "_"):
            return category
    return "multiply" if rest.startswith("multiply_") else rest.split("_", 1)[0]


def _producing_attr(inp: UsdShade.Input | None, time: Usd.TimeCode) -> Usd.Attribute | None:
    """The attribute holding ``inp``'s value: itself, or the interface input it is connected to."""
    if not inp:
        return None
    for attr in inp.GetValueProducingAttributes():
        if not UsdShade.Output.IsOutput(attr):
            return attr
    return inp.GetAttr()


def _value(shader: UsdShade.Shader, name: str, time: Usd.TimeCode) -> Any:
    attr = _producing_attr(shader.GetInput(name), time)
    return attr.Get(time) if attr is not None else None


def _vec2(value: Any, default: tuple[float, float]) -> tuple[float, float]:
    if value is None:
        return default
    a = np.asarray(value, dtype=np.float64).reshape(-1)
    return (float(a[0]), float(a[1])) if a.size >= 2 else (float(a[0]), float(a[0])) if a.size else default


def transform_uvs(uvs: np.ndarray, xf: UvTransform) -> np.ndarray:
    """A mesh's (V, 2) texture coordinates as the texture samples them: ``uv * scale + offset``."""
    return uvs * np.array(xf[:2], dtype=uvs.dtype) + np.array(xf[2:], dtype=uvs.dtype)
