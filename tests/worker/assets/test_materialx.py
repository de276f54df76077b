"""MaterialX: .mtlx documents in the USD layer stack, and MaterialX shaders authored directly in USD.

Every fixture is written here: documents with the ``materialx`` package, layers with pxr, textures as small PNGs.
"""

from __future__ import annotations

import numpy as np
import pytest

pxr = pytest.importorskip("pxr")
mx = pytest.importorskip("MaterialX")
from asset_builders import (  # noqa: E402
    BOTTOM_LEFT,
    BOTTOM_RIGHT,
    TOP_LEFT,
    TOP_RIGHT,
    linear,
    quadrant_image,
    sample,
    usd_quad,
)
from PIL import Image  # noqa: E402
from pxr import Sdf, Usd, UsdGeom, UsdShade  # noqa: E402

from nbvh.worker.assets import load_asset  # noqa: E402
from nbvh.worker.intake import errors  # noqa: E402
from nbvh.worker.intake.errors import AssetError  # noqa: E402

MID = (128, 64, 200)  # a texel whose sRGB and linear readings differ in every channel
ST = [(0.1, 0.1), (0.9, 0.1), (0.9, 0.9), (0.1, 0.9)]  # per corner of usd_quad: (0,0) (1,0) (1,1) (0,1)


# --- MaterialX documents --------------------------------------------------------------------------------------


def mtlx_doc():
    return mx.createDocument()


def image_graph(doc, name: str, file: str, *, tiled=None, colorspace=None, texcoord_index=None, default=None):
    """A node graph ``name`` with one image (or tiledimage when ``tiled`` = (uvtiling, uvoffset)) -> ``out``."""
    graph = doc.addNodeGraph(name)
    node = graph.addNode("tiledimage" if tiled else "image", "img", "color3")
    node.setInputValue("file", file, "filename")
    if colorspace:
        node.getInput("file").setAttribute("colorspace", colorspace)
    if tiled:
        node.setInputValue("uvtiling", mx.Vector2(*tiled[0]))
        node.setInputValue("uvoffset", mx.Vector2(*tiled[1]))
    if default is not None:
        node.setInputValue("default", mx.Color3(*default))
    if texcoord_index is not None:
        tc = graph.addNode("texcoord", "uv", "vector2")
        tc.setInputValue("index", texcoord_index)
        node.addInput("texcoord", "vector2").setConnectedNode(tc)
    graph.addOutput("out", "color3").setConnectedNode(node)
    return graph


def add_material(doc, name: str, category: str = "standard_surface", *, color=None, graph=None, inputs=None):
    """A surfacematerial ``name`` whose ``category`` shader takes its base colour from ``color`` or ``graph``."""
    color_input = "diffuseColor" if category == "UsdPreviewSurface" else "base_color"
    shader = doc.addNode(category, f"SR_{name}", "surfaceshader")
    base = shader.addInput(color_input, "color3")
    if graph is not None:
        base.setConnectedOutput(graph.getOutput("out"))
    else:
        base.setValue(mx.Color3(*color))
    for key, value in (inputs or {}).items():
        shader.setInputValue(key, value)
    doc.addMaterialNode(name, shader)
    return shader


def write_mtlx(doc, path) -> None:
    ok, message = doc.validate()
    assert ok, message
    mx.writeToXmlFile(doc, str(path))


# --- USD layers -----------------------------------------------------------------------------------------------


def new_stage(path):
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, "Y")
    return stage


def quad(stage, path: str, *, x: float = 0.0, st=ST, st_name: str = "st", display=None):
    mesh = usd_quad(stage, path)
    mesh.AddTranslateOp().Set((x, 0.0, 0.0))
    if st is not None:
        pv = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar(st_name, Sdf.ValueTypeNames.TexCoord2fArray, "vertex")
        pv.Set(st)
    if display is not None:
        mesh.CreateDisplayColorPrimvar().Set([display])
    return mesh


def bind_path(prim, material_path: str) -> None:
    """A direct binding by path: the target only exists once the .mtlx is composed."""
    UsdShade.MaterialBindingAPI.Apply(prim)
    prim.CreateRelationship("material:binding").SetTargets([Sdf.Path(material_path)])


def looks_stage(path, mtlx: str, bindings: dict[str, str], **quad_args):
    """/World/MaterialX references ``mtlx`` (as usd-wg's MaterialX samples do) and quads are bound to its
    materials: ``bindings`` maps mesh name -> material name; meshes are placed 2 apart along x in order."""
    stage = new_stage(path)
    stage.DefinePrim("/World/MaterialX").GetReferences().AddReference(mtlx, "/MaterialX")
    for i, (mesh, material) in enumerate(bindings.items()):
        m = quad(stage, f"/World/{mesh}", x=2.0 * i, **quad_args)
        bind_path(m.GetPrim(), f"/World/MaterialX/Materials/{material}")
    stage.Save()
    return stage


def material_of(scene, x: float):
    """The material of the first triangle whose centroid lies within the quad placed at ``x``."""
    centroids = scene.positions[scene.triangles].mean(axis=1)
    t = int(np.argmax(np.abs(centroids[:, 0] - (x + 0.5)) < 0.5))
    return scene.materials[scene.material_ids[t]], t


def corner_uv(scene, corner):
    """The texture coordinate of the vertex at quad corner ``corner`` (x, y)."""
    for v in range(scene.vertex_count):
        if np.allclose(scene.positions[v, :2], corner, atol=1e-5):
            return scene.uvs[v]
    raise AssertionError(corner)


def uniform_png(path, rgb8=MID):
    Image.fromarray(np.full((4, 4, 3), rgb8, np.uint8)).save(path)


def wrap(uv):
    return np.asarray(uv, np.float64) % 1.0


# --- tests ----------------------------------------------------------------------------------------------------


def test_without_plugin_mtlx_composes_through_in_memory_layer(tmp_path):
    """usd-core has no usdMtlx plugin: before this, the reference made the import fail as ``unreadable``."""
    assert Sdf.FileFormat.FindByExtension("mtlx") is None
    quadrant_image().save(tmp_path / "quad.png")
    doc = mtlx_doc()
    add_material(doc, "Tex", graph=image_graph(doc, "NG_tex", "quad.png", colorspace="srgb_texture"))
    write_mtlx(doc, tmp_path / "look.mtlx")
    looks_stage(tmp_path / "scene.usda", "./look.mtlx", {"A": "Tex"})
    asset = load_asset(tmp_path / "scene.usda")
    s, r = asset.scene, asset.report
    assert r.triangles == 2 and r.textures == ["quad.png"] and r.missing_textures == []
    assert not [w for w in r.warnings if "composition" in w], r.warnings
    m, _ = material_of(s, 0.0)
    px = s.textures[m.texture].pixels
    np.testing.assert_allclose(m.base_color, 1.0)
    for corner, expected in (((0, 0), BOTTOM_LEFT), ((1, 0), BOTTOM_RIGHT), ((1, 1), TOP_RIGHT), ((0, 1), TOP_LEFT)):
        np.testing.assert_allclose(sample(px, corner_uv(s, corner)), linear(expected), atol=1e-6)


def test_mtlx_and_its_texture_inside_a_usdz_package(tmp_path):
    """A .usdz whose layer references a .mtlx beside it in the package, whose image is in the package too: the
    document and the texture are read through Ar (usd_files.read_usd_file), never from the disk around it."""
    src = tmp_path / "src"
    src.mkdir()
    quadrant_image().save(src / "quad.png")
    doc = mtlx_doc()
    add_material(doc, "Tex", graph=image_graph(doc, "NG_tex", "quad.png", colorspace="srgb_texture"))
    write_mtlx(doc, src / "look.mtlx")
    looks_stage(src / "scene.usda", "./look.mtlx", {"A": "Tex"})
    package = tmp_path / "look.usdz"
    writer = Sdf.ZipFileWriter.CreateNew(str(package))
    for name in ("scene.usda", "look.mtlx", "quad.png"):  # the root layer first, as a .usdz wants
        writer.AddFile(str(src / name), name)
    writer.Save()
    asset = load_asset(package)
    s, r = asset.scene, asset.report
    assert r.triangles == 2 and r.missing_textures == [] and r.textures == ["look.usdz[quad.png]"], r
    m, _ = material_of(s, 0.0)
    np.testing.assert_allclose(
        sample(s.textures[m.texture].pixels, corner_uv(s, (1, 0))), linear(BOTTOM_RIGHT), atol=1e-6
    )


def test_constant_base_colour_of_each_surface_shader(tmp_path):
    doc = mtlx_doc()
    add_material(doc, "SS", "standard_surface", color=(0.8, 0.4, 0.2), inputs={"base": 0.5})
    add_material(doc, "PBR", "open_pbr_surface", color=(0.1, 0.2, 0.3))
    add_material(doc, "GLTF", "gltf_pbr", color=(0.3, 0.6, 0.9))
    add_material(doc, "PREV", "UsdPreviewSurface", color=(0.05, 0.5, 0.7))
    write_mtlx(doc, tmp_path / "look.mtlx")
    names = {"A": "SS", "B": "PBR", "C": "GLTF", "D": "PREV"}
    looks_stage(tmp_path / "scene.usda", "./look.mtlx", names, st=None)
    asset = load_asset(tmp_path / "scene.usda")
    s = asset.scene
    assert asset.report.triangles == 8
    expected = [(0.4, 0.2, 0.1), (0.1, 0.2, 0.3), (0.3, 0.6, 0.9), (0.05, 0.5, 0.7)]  # base 0.5 x base_color
    for i, color in enumerate(expected):
        m, _ = material_of(s, 2.0 * i)
        assert m.texture is None
        np.testing.assert_allclose(m.base_color, color, atol=1e-6)


def test_colour_space_srgb_versus_linear_texture(tmp_path):
    uniform_png(tmp_path / "mid.png")
    doc = mtlx_doc()
    add_material(doc, "Srgb", graph=image_graph(doc, "NG_s", "mid.png", colorspace="srgb_texture"))
    add_material(doc, "Lin", graph=image_graph(doc, "NG_l", "mid.png", colorspace="lin_rec709"))
    add_material(doc, "Untagged", graph=image_graph(doc, "NG_u", "mid.png"))
    write_mtlx(doc, tmp_path / "look.mtlx")
    looks_stage(tmp_path / "scene.usda", "./look.mtlx", {"A": "Srgb", "B": "Lin", "C": "Untagged"})
    s = load_asset(tmp_path / "scene.usda").scene
    texel = {x: s.textures[material_of(s, x)[0].texture].pixels[0, 0] for x in (0.0, 2.0, 4.0)}
    np.testing.assert_allclose(texel[0.0], linear(MID), atol=1e-6)
    np.testing.assert_allclose(texel[2.0], np.array(MID) / 255.0, atol=1e-6)
    # MaterialX: an untagged image is in the working colour space (lin_rec709), so it is not decoded as sRGB.
    np.testing.assert_allclose(texel[4.0], np.array(MID) / 255.0, atol=1e-6)


def test_tiledimage_uvtiling_and_uvoffset_transform_texture_coordinates(tmp_path):
    quadrant_image().save(tmp_path / "quad.png")
    doc = mtlx_doc()
    graph = image_graph(doc, "NG_t", "quad.png", tiled=((2.0, 3.0), (0.5, 0.25)), colorspace="srgb_texture")
    add_material(doc, "Tiled", graph=graph)
    write_mtlx(doc, tmp_path / "look.mtlx")
    looks_stage(tmp_path / "scene.usda", "./look.mtlx", {"A": "Tiled"})
    s = load_asset(tmp_path / "scene.usda").scene
    m, _ = material_of(s, 0.0)
    px = s.textures[m.texture].pixels
    assert s.textures[m.texture].wrap == "repeat"
    for corner, st in zip(((0, 0), (1, 0), (1, 1), (0, 1)), ST):
        # MaterialX's tiledimage samples at uv * uvtiling - uvoffset.
        expected_uv = (st[0] * 2.0 - 0.5, st[1] * 3.0 - 0.25)
        np.testing.assert_allclose(corner_uv(s, corner), expected_uv, atol=1e-6)
    # st (0.1, 0.1) -> (-0.3, 0.05) -> wrapped (0.7, 0.05): the bottom-right quadrant.
    np.testing.assert_allclose(sample(px, wrap(corner_uv(s, (0, 0)))), linear(BOTTOM_RIGHT), atol=1e-6)
    # st (0.9, 0.9) -> (1.3, 2.45) -> wrapped (0.3, 0.45): the bottom-left quadrant.
    np.testing.assert_allclose(sample(px, wrap(corner_uv(s, (1, 1)))), linear(BOTTOM_LEFT), atol=1e-6)


def test_texcoord_index_selects_the_second_uv_set(tmp_path):
    quadrant_image().save(tmp_path / "quad.png")
    doc = mtlx_doc()
    add_material(doc, "T1", graph=image_graph(doc, "NG", "quad.png", colorspace="srgb_texture", texcoord_index=1))
    write_mtlx(doc, tmp_path / "look.mtlx")
    stage = looks_stage(tmp_path / "scene.usda", "./look.mtlx", {"A": "T1"})
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/World/A"))
    flipped = [(1.0 - u, 1.0 - v) for u, v in ST]  # set 1 rotates the texture by 180 degrees
    UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("st1", Sdf.ValueTypeNames.TexCoord2fArray, "vertex").Set(flipped)
    stage.Save()
    s = load_asset(tmp_path / "scene.usda").scene
    np.testing.assert_allclose(corner_uv(s, (0, 0)), (0.9, 0.9), atol=1e-6)
    px = s.textures[0].pixels
    np.testing.assert_allclose(sample(px, corner_uv(s, (0, 0))), linear(TOP_RIGHT), atol=1e-6)


def test_payload_and_sublayer_of_a_mtlx_document(tmp_path):
    doc = mtlx_doc()
    add_material(doc, "Red", color=(1.0, 0.0, 0.0))
    write_mtlx(doc, tmp_path / "look.mtlx")
    stage = new_stage(tmp_path / "scene.usda")
    stage.GetRootLayer().subLayerPaths.append("./look.mtlx")  # materials at /MaterialX/Materials
    stage.DefinePrim("/Looks").GetPayloads().AddPayload("./look.mtlx")  # the default prim, /MaterialX
    bind_path(quad(stage, "/A", st=None).GetPrim(), "/MaterialX/Materials/Red")
    bind_path(quad(stage, "/B", x=2.0, st=None).GetPrim(), "/Looks/Materials/Red")
    stage.Save()
    s = load_asset(tmp_path / "scene.usda").scene
    for x in (0.0, 2.0):
        np.testing.assert_allclose(material_of(s, x)[0].base_color, (1.0, 0.0, 0.0))


@pytest.mark.parametrize("selection, expected", [("red", (1.0, 0.0, 0.0)), ("blue", (0.0, 0.0, 1.0))])
def test_variant_set_switches_the_binding(tmp_path, selection, expected):
    red, blue = mtlx_doc(), mtlx_doc()
    add_material(red, "Paint", color=(1.0, 0.0, 0.0))
    add_material(blue, "Paint", color=(0.0, 0.0, 1.0))
    write_mtlx(red, tmp_path / "red.mtlx")
    write_mtlx(blue, tmp_path / "blue.mtlx")
    stage = new_stage(tmp_path / "scene.usda")
    stage.DefinePrim("/Looks")
    quad(stage, "/World/A", st=None)
    vset = stage.GetPrimAtPath("/World").GetVariantSets().AddVariantSet("look")
    for name in ("red", "blue"):  # each variant references its own document and binds its material
        vset.AddVariant(name)
        vset.SetVariantSelection(name)
        with vset.GetVariantEditContext():
            stage.DefinePrim(f"/World/Looks_{name}").GetReferences().AddReference(f"./{name}.mtlx", "/MaterialX")
            bind_path(stage.GetPrimAtPath("/World/A"), f"/World/Looks_{name}/Materials/Paint")
    vset.SetVariantSelection(selection)
    stage.Save()
    s = load_asset(tmp_path / "scene.usda").scene
    np.testing.assert_allclose(material_of(s, 0.0)[0].base_color, expected)


def test_collection_based_binding_reaches_mtlx_material(tmp_path):
    doc = mtlx_doc()
    add_material(doc, "Green", "open_pbr_surface", color=(0.0, 1.0, 0.0))
    write_mtlx(doc, tmp_path / "look.mtlx")
    stage = new_stage(tmp_path / "scene.usda")
    stage.DefinePrim("/World/MaterialX").GetReferences().AddReference("./look.mtlx", "/MaterialX")
    quad(stage, "/World/Geo/A", st=None)
    quad(stage, "/World/Geo/B", x=2.0, st=None, display=(1.0, 0.5, 0.0))  # not in the collection
    world = stage.GetPrimAtPath("/World")
    coll = Usd.CollectionAPI.Apply(world, "greens")
    coll.CreateIncludesRel().AddTarget("/World/Geo/A")
    UsdShade.MaterialBindingAPI.Apply(world)
    rel = world.CreateRelationship("material:binding:collection:greens")
    rel.SetTargets([Sdf.Path("/World.collection:greens"), Sdf.Path("/World/MaterialX/Materials/Green")])
    stage.Save()
    s = load_asset(tmp_path / "scene.usda").scene
    np.testing.assert_allclose(material_of(s, 0.0)[0].base_color, (0.0, 1.0, 0.0))
    _, t = material_of(s, 2.0)  # unbound: its displayColor
    np.testing.assert_allclose(s.vertex_colors[s.triangles[t, 0]], (1.0, 0.5, 0.0))


def _noise_material(doc):
    graph = doc.addNodeGraph("NG_noise")
    noise = graph.addNode("noise3d", "noise", "color3")
    noise.setInputValue("amplitude", mx.Vector3(1.0, 1.0, 1.0))
    graph.addOutput("out", "color3").setConnectedNode(noise)
    return add_material(doc, "Noisy", graph=graph, inputs={"base": 0.5})


def test_procedural_node_graph_falls_back_to_display_color_or_constant(tmp_path):
    doc = mtlx_doc()
    _noise_material(doc)
    write_mtlx(doc, tmp_path / "look.mtlx")
    stage = looks_stage(tmp_path / "scene.usda", "./look.mtlx", {"A": "Noisy", "B": "Noisy"}, st=None)
    UsdGeom.Mesh(stage.GetPrimAtPath("/World/A")).CreateDisplayColorPrimvar().Set([(0.9, 0.1, 0.1)])
    stage.Save()
    asset = load_asset(tmp_path / "scene.usda")
    s, r = asset.scene, asset.report
    warning = [w for w in r.warnings if "noise3d" in w]
    assert len(warning) == 1 and "/World/MaterialX/Materials/Noisy" in warning[0], r.warnings
    assert "displayColor" in warning[0] and "cannot be evaluated" in warning[0]
    m_a, t_a = material_of(s, 0.0)
    np.testing.assert_allclose(m_a.base_color, 1.0)
    np.testing.assert_allclose(s.vertex_colors[s.triangles[t_a, 0]], (0.9, 0.1, 0.1), atol=1e-6)
    m_b, _ = material_of(s, 2.0)  # no displayColor: base 0.5 x standard_surface's default base_color 0.8
    np.testing.assert_allclose(m_b.base_color, (0.4, 0.4, 0.4), atol=1e-6)


def test_missing_mtlx_document_warns_and_imports_geometry(tmp_path):
    looks_stage(tmp_path / "scene.usda", "./gone.mtlx", {"A": "Red"}, st=None, display=(0.0, 1.0, 0.0))
    asset = load_asset(tmp_path / "scene.usda")
    assert asset.report.triangles == 2
    assert any("gone.mtlx" in w and "not found" in w for w in asset.report.warnings), asset.report.warnings
    _, t = material_of(asset.scene, 0.0)  # the binding target does not exist: displayColor, as unbound
    np.testing.assert_allclose(asset.scene.vertex_colors[asset.scene.triangles[t, 0]], (0.0, 1.0, 0.0))


def test_unparsable_mtlx_document_is_a_warning(tmp_path):
    (tmp_path / "bad.mtlx").write_text("<materialx version='1.39'><standard_surface")
    looks_stage(tmp_path / "scene.usda", "./bad.mtlx", {"A": "Red"}, st=None)
    asset = load_asset(tmp_path / "scene.usda")
    assert asset.report.triangles == 2
    assert any("bad.mtlx" in w and "cannot read MaterialX" in w for w in asset.report.warnings)


def test_mtlx_outside_the_asset_root_is_refused(tmp_path):
    (tmp_path / "asset").mkdir()
    doc = mtlx_doc()
    add_material(doc, "Red", color=(1.0, 0.0, 0.0))
    write_mtlx(doc, tmp_path / "outside.mtlx")
    looks_stage(tmp_path / "asset" / "scene.usda", "../outside.mtlx", {"A": "Red"}, st=None)
    with pytest.raises(AssetError) as exc:
        load_asset(tmp_path / "asset" / "scene.usda")
    assert exc.value.code == errors.OUTSIDE_REFERENCE and "outside.mtlx" in exc.value.message


def test_xinclude_outside_the_asset_root_is_refused(tmp_path):
    (tmp_path / "asset").mkdir()
    lib = mtlx_doc()
    add_material(lib, "Red", color=(1.0, 0.0, 0.0))
    write_mtlx(lib, tmp_path / "lib.mtlx")
    (tmp_path / "asset" / "look.mtlx").write_text(
        '<?xml version="1.0"?>\n<materialx version="1.39" xmlns:xi="http://www.w3.org/2001/XInclude">\n'
        '  <xi:include href="../lib.mtlx" />\n</materialx>\n'
    )
    looks_stage(tmp_path / "asset" / "scene.usda", "./look.mtlx", {"A": "Red"}, st=None)
    with pytest.raises(AssetError) as exc:
        load_asset(tmp_path / "asset" / "scene.usda")
    assert exc.value.code == errors.OUTSIDE_REFERENCE and "lib.mtlx" in exc.value.message
    # The same include inside the root is followed: its material composes.
    (tmp_path / "lib.mtlx").rename(tmp_path / "asset" / "lib.mtlx")
    text = (tmp_path / "asset" / "look.mtlx").read_text().replace("../lib.mtlx", "lib.mtlx")
    (tmp_path / "asset" / "look.mtlx").write_text(text)
    s = load_asset(tmp_path / "asset" / "scene.usda").scene
    np.testing.assert_allclose(material_of(s, 0.0)[0].base_color, (1.0, 0.0, 0.0))


def test_mtlx_texture_missing_or_outside_follows_the_texture_rule(tmp_path):
    (tmp_path / "asset").mkdir()
    uniform_png(tmp_path / "outside.png")
    doc = mtlx_doc()
    add_material(doc, "Lost", graph=image_graph(doc, "NG", "tex/missing.png", default=(0.1, 0.2, 0.3)))
    write_mtlx(doc, tmp_path / "asset" / "look.mtlx")
    looks_stage(tmp_path / "asset" / "scene.usda", "./look.mtlx", {"A": "Lost"})
    asset = load_asset(tmp_path / "asset" / "scene.usda")
    assert asset.report.missing_textures == ["tex/missing.png"]
    m, _ = material_of(asset.scene, 0.0)
    assert m.texture is None
    np.testing.assert_allclose(m.base_color, (0.1, 0.2, 0.3), atol=1e-6)  # the image node's default

    doc = mtlx_doc()
    add_material(doc, "Lost", graph=image_graph(doc, "NG", "../outside.png"))  # same name: still bound
    write_mtlx(doc, tmp_path / "asset" / "look.mtlx")
    with pytest.raises(AssetError) as exc:
        load_asset(tmp_path / "asset" / "scene.usda")
    assert exc.value.code == errors.OUTSIDE_REFERENCE and "outside.png" in exc.value.message


# --- MaterialX shaders authored in USD (Houdini / Maya style) --------------------------------------------------


def _usd_mtlx_material(stage, path: str, texture: str, *, color_space: str, varname: str | None, place2d=None):
    """UsdShade prims as Houdini writes MaterialX: outputs:mtlx:surface -> ND_standard_surface, base_color from
    a NodeGraph output fed by ND_image_color3, its texcoord from ND_geompropvalue_vector2 (optionally through
    ND_place2d_vector2 with ``place2d`` = (scale, offset))."""
    material = UsdShade.Material.Define(stage, path)
    surface = UsdShade.Shader.Define(stage, f"{path}/mtlxstandard_surface")
    surface.CreateIdAttr("ND_standard_surface_surfaceshader")
    graph = UsdShade.NodeGraph.Define(stage, f"{path}/NG")
    image = UsdShade.Shader.Define(stage, f"{path}/NG/image")
    image.CreateIdAttr("ND_image_color3")
    # The file path reaches the image through the node graph's interface input, as Houdini promotes it.
    file_in = graph.CreateInput("file", Sdf.ValueTypeNames.Asset)
    file_in.Set(texture)
    file_in.GetAttr().SetColorSpace(color_space)
    image.CreateInput("file", Sdf.ValueTypeNames.Asset).ConnectToSource(file_in)
    image.CreateOutput("out", Sdf.ValueTypeNames.Color3f)
    uv_source = None
    if varname is not None:
        reader = UsdShade.Shader.Define(stage, f"{path}/NG/uv")
        reader.CreateIdAttr("ND_geompropvalue_vector2")
        reader.CreateInput("geomprop", Sdf.ValueTypeNames.String).Set(varname)
        uv_source = reader.CreateOutput("out", Sdf.ValueTypeNames.Float2)
    if place2d is not None:
        place = UsdShade.Shader.Define(stage, f"{path}/NG/place")
        place.CreateIdAttr("ND_place2d_vector2")
        place.CreateInput("scale", Sdf.ValueTypeNames.Float2).Set(place2d[0])
        place.CreateInput("offset", Sdf.ValueTypeNames.Float2).Set(place2d[1])
        if uv_source is not None:
            place.CreateInput("texcoord", Sdf.ValueTypeNames.Float2).ConnectToSource(uv_source)
        uv_source = place.CreateOutput("out", Sdf.ValueTypeNames.Float2)
    if uv_source is not None:
        image.CreateInput("texcoord", Sdf.ValueTypeNames.Float2).ConnectToSource(uv_source)
    out = graph.CreateOutput("base_color", Sdf.ValueTypeNames.Color3f)
    out.ConnectToSource(image.ConnectableAPI(), "out")
    surface.CreateInput("base_color", Sdf.ValueTypeNames.Color3f).ConnectToSource(out)
    material.CreateSurfaceOutput("mtlx").ConnectToSource(surface.ConnectableAPI(), "surface")
    return material


def test_usd_authored_materialx_network_with_geompropvalue_uv_set(tmp_path):
    quadrant_image().save(tmp_path / "quad.png")
    stage = new_stage(tmp_path / "h.usda")
    mesh = quad(stage, "/Geo/A", st_name="uv2")  # only a non-default set: the reader names it
    material = _usd_mtlx_material(stage, "/Mat/M", "./quad.png", color_space="srgb_texture", varname="uv2")
    UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim()).Bind(material)
    stage.Save()
    asset = load_asset(tmp_path / "h.usda")
    s = asset.scene
    assert asset.report.textures == ["quad.png"], asset.report.warnings
    px = s.textures[0].pixels
    np.testing.assert_allclose(sample(px, corner_uv(s, (0, 1))), linear(TOP_LEFT), atol=1e-6)
    np.testing.assert_allclose(sample(px, corner_uv(s, (1, 0))), linear(BOTTOM_RIGHT), atol=1e-6)


def test_usd_authored_place2d_scales_and_offsets(tmp_path):
    uniform_png(tmp_path / "mid.png")
    stage = new_stage(tmp_path / "p.usda")
    mesh = quad(stage, "/Geo/A")
    material = _usd_mtlx_material(
        stage, "/Mat/M", "./mid.png", color_space="lin_rec709", varname=None, place2d=((0.5, 0.25), (0.1, 0.2))
    )
    UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim()).Bind(material)
    stage.Save()
    s = load_asset(tmp_path / "p.usda").scene
    np.testing.assert_allclose(s.textures[0].pixels[0, 0], np.array(MID) / 255.0, atol=1e-6)
    for corner, st in zip(((0, 0), (1, 0), (1, 1), (0, 1)), ST):
        # place2d (pivot 0, no rotation, SRT order): uv / scale - offset
        np.testing.assert_allclose(corner_uv(s, corner), (st[0] / 0.5 - 0.1, st[1] / 0.25 - 0.2), atol=1e-6)


def test_mdl_and_osl_materials_fall_back_with_reason(tmp_path):
    stage = new_stage(tmp_path / "m.usda")
    mdl = UsdShade.Material.Define(stage, "/Mat/Mdl")
    shader = UsdShade.Shader.Define(stage, "/Mat/Mdl/Shader")
    shader.SetSourceAsset(Sdf.AssetPath("OmniPBR.mdl"), "mdl")
    mdl.CreateSurfaceOutput("mdl").ConnectToSource(shader.ConnectableAPI(), "out")
    osl = UsdShade.Material.Define(stage, "/Mat/Osl")
    oshader = UsdShade.Shader.Define(stage, "/Mat/Osl/Shader")
    oshader.SetSourceAsset(Sdf.AssetPath("plastic.osl"), "osl")
    osl.CreateSurfaceOutput().ConnectToSource(oshader.ConnectableAPI(), "out")
    a = quad(stage, "/A", st=None, display=(0.0, 0.0, 1.0))
    b = quad(stage, "/B", x=2.0, st=None)
    UsdShade.MaterialBindingAPI.Apply(a.GetPrim()).Bind(mdl)
    UsdShade.MaterialBindingAPI.Apply(b.GetPrim()).Bind(osl)
    stage.Save()
    asset = load_asset(tmp_path / "m.usda")
    s, warnings = asset.scene, asset.report.warnings
    assert any("/Mat/Mdl" in w and "'mdl' render context" in w for w in warnings), warnings
    assert any("/Mat/Osl" in w and "osl" in w and "cannot be evaluated" in w for w in warnings), warnings
    _, t = material_of(s, 0.0)
    np.testing.assert_allclose(s.vertex_colors[s.triangles[t, 0]], (0.0, 0.0, 1.0))
    np.testing.assert_allclose(material_of(s, 2.0)[0].base_color, 0.8, atol=1e-6)  # grey: no displayColor


def test_repeated_import_while_another_stage_holds_the_layer(tmp_path):
    """The substitution edits the referencing layer in memory only; an import finding it edited (a stage
    elsewhere in the process still holds it) reads the file again instead of the stale in-memory edit."""
    doc = mtlx_doc()
    add_material(doc, "Red", color=(1.0, 0.0, 0.0))
    write_mtlx(doc, tmp_path / "look.mtlx")
    looks_stage(tmp_path / "scene.usda", "./look.mtlx", {"A": "Red"}, st=None)
    held = Usd.Stage.Open(str(tmp_path / "scene.usda"))
    for _ in range(2):
        s = load_asset(tmp_path / "scene.usda").scene
        np.testing.assert_allclose(material_of(s, 0.0)[0].base_color, (1.0, 0.0, 0.0))
    assert held.GetPrimAtPath("/World/A")
