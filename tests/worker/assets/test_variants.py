"""Variant selections: the authored one by default, --variant SET=NAME / /Prim{SET=NAME} on request, nested sets,
kits that reuse set names, clear errors, and every set listed in the report."""

from __future__ import annotations

import numpy as np
import pytest

pxr = pytest.importorskip("pxr")
from asset_builders import usd_mesh  # noqa: E402
from pxr import Usd, UsdGeom  # noqa: E402

from nbvh.proto.variants import VariantChoice  # noqa: E402
from nbvh.worker.assets import AssetError, ImportOptions, load_asset  # noqa: E402


def square(stage, path: str, size: float, x: float = 0.0):
    """A square of side ``size`` whose lower-left corner sits at (x, 0, 0): two triangles."""
    pts = [(x, 0, 0), (x + size, 0, 0), (x + size, size, 0), (x, size, 0)]
    return usd_mesh(stage, path, pts, [4], [0, 1, 2, 3])


def add_variants(prim, set_name: str, bodies: dict, selected: str):
    """A variant set on ``prim``; ``bodies[name](stage)`` authors each variant's contents."""
    vset = prim.GetVariantSets().AddVariantSet(set_name)
    for name, body in bodies.items():
        vset.AddVariant(name)
        vset.SetVariantSelection(name)
        with vset.GetVariantEditContext():
            body(prim.GetStage())
    vset.SetVariantSelection(selected)
    return vset


def width(scene) -> float:
    lo, hi = scene.bounds()
    return float(hi[0] - lo[0])


@pytest.fixture
def chair(tmp_path):
    """/Chair: set `size` {small (1 wide), big (4 wide, itself with a nested set `legs` {three, four})}, authored
    small; /Table beside it has its own `size` set {small, huge}."""
    path = tmp_path / "chair.usda"
    stage = Usd.Stage.CreateNew(str(path))
    chair = UsdGeom.Xform.Define(stage, "/Chair").GetPrim()

    def big(st):
        square(st, "/Chair/Seat", 4.0)
        legs = st.GetPrimAtPath("/Chair/Seat")
        add_variants(
            legs,
            "legs",
            {
                "three": lambda s: [square(s, f"/Chair/Seat/Leg{i}", 0.1, 10 + i) for i in range(3)],
                "four": lambda s: [square(s, f"/Chair/Seat/Leg{i}", 0.1, 10 + i) for i in range(4)],
            },
            "three",
        )

    add_variants(chair, "size", {"small": lambda st: square(st, "/Chair/Seat", 1.0), "big": big}, "small")
    table = UsdGeom.Xform.Define(stage, "/Table").GetPrim()
    UsdGeom.XformCommonAPI(table).SetTranslate((-20.0, 0.0, 0.0))
    add_variants(
        table,
        "size",
        {"small": lambda st: square(st, "/Table/Top", 1.0), "huge": lambda st: square(st, "/Table/Top", 8.0)},
        "small",
    )
    stage.GetRootLayer().Save()
    return path


def select(*texts: str) -> ImportOptions:
    return ImportOptions.with_variants(texts)


def test_the_authored_selection_is_imported_and_every_set_listed(chair):
    asset = load_asset(chair)
    assert asset.report.triangles == 4  # the small seat and the small table top
    assert asset.report.variant_sets == [
        {"prim": "/Chair", "set": "size", "selection": "small", "variants": ["big", "small"]},
        {"prim": "/Table", "set": "size", "selection": "small", "variants": ["huge", "small"]},
    ]


def test_a_scoped_choice_selects_on_that_prim_only(chair):
    asset = load_asset(chair, options=select("/Chair{size=big}"))
    # The big seat (2) with its nested set at its authored 'three' legs (6), and the small table top (2).
    assert asset.report.triangles == 10
    sets = {(v["prim"], v["set"]): v["selection"] for v in asset.report.variant_sets}
    assert sets == {("/Chair", "size"): "big", ("/Chair/Seat", "legs"): "three", ("/Table", "size"): "small"}


def test_a_nested_set_revealed_by_a_selection_takes_its_choice_too(chair):
    asset = load_asset(chair, options=select("/Chair{size=big}", "legs=four"))
    assert asset.report.triangles == 2 + 8 + 2
    assert {v["set"]: v["selection"] for v in asset.report.variant_sets if v["prim"].startswith("/Chair")} == {
        "size": "big",
        "legs": "four",
    }


def test_an_unscoped_choice_applies_wherever_the_set_has_the_variant(chair):
    # Only /Chair's `size` has "big"; /Table's has "huge". Neither is an error: kits reuse set names.
    assert load_asset(chair, options=select("size=big")).report.triangles == 2 + 6 + 2
    both = load_asset(chair, options=select("size=big", "size=huge"))
    assert width(both.scene) == pytest.approx(20.0 + 12.1)  # the huge table top from x=-20; the last leg to 12.1
    assert both.report.triangles == 2 + 6 + 2


def test_later_choices_win(chair):
    asset = load_asset(chair, options=select("/Chair{size=big}", "/Chair{size=small}"))
    assert asset.report.triangles == 4


def test_the_selection_is_not_written_to_the_asset(chair):
    before = chair.read_bytes()
    load_asset(chair, options=select("size=big"))
    assert chair.read_bytes() == before
    assert load_asset(chair).report.triangles == 4  # and a later import without choices sees the authored one


@pytest.mark.parametrize(
    "choice, message",
    [
        ("size=giant", "no variant set 'size' has a variant 'giant' (between them they have: big, huge, small)"),
        ("/Chair{size=huge}", "/Chair's variant set 'size' has no variant 'huge' (it has: big, small)"),
        ("color=red", "no prim has a variant set 'color'; the asset's sets: size"),
        ("/Sofa{size=big}", "the stage has no prim /Sofa"),
        ("/Chair{color=red}", "/Chair has no variant set 'color' (its sets: size)"),
        ("legs=four", "no prim has a variant set 'legs'"),  # only inside the unselected 'big'
    ],
)
def test_a_choice_that_selects_nothing_is_an_error(chair, choice, message):
    with pytest.raises(AssetError) as err:
        load_asset(chair, options=select(choice))
    assert err.value.code == "unknown_variant"
    assert message in str(err.value) and str(VariantChoice.__name__) not in str(err.value)


def test_sets_inside_native_instances_cannot_be_selected_per_instance(tmp_path):
    proto = Usd.Stage.CreateNew(str(tmp_path / "lamp.usda"))
    lamp = UsdGeom.Xform.Define(proto, "/Lamp").GetPrim()
    shade = UsdGeom.Xform.Define(proto, "/Lamp/Shade").GetPrim()
    add_variants(
        shade,
        "shape",
        {"round": lambda s: square(s, "/Lamp/Shade/Geo", 1.0), "wide": lambda s: square(s, "/Lamp/Shade/Geo", 3.0)},
        "round",
    )
    proto.SetDefaultPrim(lamp)
    proto.GetRootLayer().Save()
    scene = Usd.Stage.CreateNew(str(tmp_path / "room.usda"))
    for i in range(2):
        inst = UsdGeom.Xform.Define(scene, f"/Room/Lamp{i}").GetPrim()
        inst.GetReferences().AddReference("./lamp.usda")
        inst.SetInstanceable(True)
    scene.GetRootLayer().Save()
    with pytest.raises(AssetError, match="only inside native instances") as err:
        load_asset(tmp_path / "room.usda", options=select("shape=wide"))
    assert err.value.code == "unknown_variant"
    with pytest.raises(AssetError, match="lies inside a native instance"):
        load_asset(tmp_path / "room.usda", options=select("/Room/Lamp0/Shade{shape=wide}"))


def test_a_selection_cannot_reach_outside_the_asset_root(tmp_path):
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    other = Usd.Stage.CreateNew(str(outside / "part.usda"))
    square(other, "/Part/Geo", 1.0)
    other.SetDefaultPrim(other.GetPrimAtPath("/Part"))
    other.GetRootLayer().Save()
    asset_dir = tmp_path / "asset"
    asset_dir.mkdir()
    stage = Usd.Stage.CreateNew(str(asset_dir / "a.usda"))
    prim = UsdGeom.Xform.Define(stage, "/A").GetPrim()
    add_variants(
        prim,
        "source",
        {
            "local": lambda s: square(s, "/A/Geo", 1.0),
            "far": lambda s: s.GetPrimAtPath("/A").GetReferences().AddReference("../elsewhere/part.usda"),
        },
        "local",
    )
    stage.GetRootLayer().Save()
    with pytest.raises(AssetError) as err:
        load_asset(asset_dir / "a.usda", options=select("source=far"))
    assert err.value.code == "outside_reference"


def test_formats_without_variants_refuse_a_choice(tmp_path):
    obj = tmp_path / "tri.obj"
    obj.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    assert load_asset(obj).report.variant_sets == []
    with pytest.raises(AssetError, match=r"a \.obj file has no variant sets") as err:
        load_asset(obj, options=select("size=big"))
    assert err.value.code == "unknown_variant"


def test_report_round_trips_through_json(chair):
    import json

    d = load_asset(chair, options=select("size=big")).report.to_dict()
    assert json.loads(json.dumps(d))["variant_sets"][0]["selection"] == "big"
    assert np.isfinite(d["meters_per_unit"])
