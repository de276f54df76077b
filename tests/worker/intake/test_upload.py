"""Upload intake: every hostile or broken upload is rejected with its own code and a message naming the culprit.

Every bad input is generated here: zips with crafted ZipInfo entries, zips patched byte by byte (with struct) where
zipfile refuses to write the lie, GLBs cut short. Nothing is read from disk fixtures.
"""

from __future__ import annotations

import os
import stat
import struct
import zipfile
from pathlib import Path

import pytest

from nbvh.worker.assets import load_asset
from nbvh.worker.intake import (
    AssetError,
    PackageError,
    PackageLimits,
    UnpackedAsset,
    errors,
    inspect_upload,
    sanitise_filename,
    sniff_asset,
    unpack_upload,
)
from tests.support.archives import Member, member, patch, patch_member, zip_bytes
from tests.worker.assets.asset_builders import QUAD_INDICES, QUAD_POSITIONS, png_bytes, quadrant_image, write_gltf

# Imported at collection so that its half second is not charged to whichever test first calls load_asset.
trimesh = pytest.importorskip("trimesh")

# --- builders ---------------------------------------------------------------------------------------------------


def glb_bytes(tmp_path: Path) -> bytes:
    return write_gltf(tmp_path / "_quad.glb", QUAD_POSITIONS, QUAD_INDICES).read_bytes()


def usda_bytes() -> bytes:
    return (
        b'#usda 1.0\n(\n    defaultPrim = "Q"\n)\n\ndef Mesh "Q"\n{\n    int[] faceVertexCounts = [4]\n'
        b"    int[] faceVertexIndices = [0, 1, 2, 3]\n    point3f[] points = [(0, 0, 0), (1, 0, 0), (1, 1, 0), "
        b'(0, 1, 0)]\n    uniform token subdivisionScheme = "none"\n}\n'
    )


def upload(tmp_path: Path, data: bytes, name: str = "upload.bin") -> Path:
    path = tmp_path / "incoming" / name
    path.parent.mkdir(exist_ok=True)
    path.write_bytes(data)
    return path


def expect(code: str, fn, *args, needles: tuple[str, ...] = (), **kwargs) -> PackageError:
    with pytest.raises(PackageError) as info:
        fn(*args, **kwargs)
    err = info.value
    assert err.code == code, str(err)
    for needle in needles:
        assert needle in err.message, (needle, err.message)
    return err


def expect_unpack(
    code: str,
    tmp_path: Path,
    data: bytes,
    filename: str,
    *needles: str,
    root_file: str = "",
    limits: PackageLimits = PackageLimits(),
    inspect_too: bool = True,
) -> PackageError:
    """Both entry points reject the upload with ``code``, and unpacking leaves nothing behind."""
    path = upload(tmp_path, data)
    if inspect_too:
        expect(code, inspect_upload, path, filename, root_file, limits, needles=needles)
    out = tmp_path / "jobs"
    out.mkdir(exist_ok=True)
    err = expect(code, unpack_upload, path, filename, out / "asset", root_file, limits, needles=needles)
    assert list(out.iterdir()) == [], "a rejected upload must leave nothing in the destination's folder"
    return err


# --- the upload itself ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("filename", ["model.glb", "kit.zip"])
def test_empty_upload(tmp_path, filename):
    expect_unpack("empty", tmp_path, b"", filename, "empty", "0 bytes")


def test_oversized_upload(tmp_path):
    err = expect_unpack(
        "too_large",
        tmp_path,
        glb_bytes(tmp_path),
        "model.glb",
        "over the limit of 100 bytes",
        limits=PackageLimits(max_upload_bytes=100),
    )
    assert err.source == "model.glb"


@pytest.mark.parametrize(
    "filename, shown", [("model.fbx", ".fbx"), ("model", "without an extension"), ("model.tar.gz", ".gz")]
)
def test_unknown_upload_extension(tmp_path, filename, shown):
    expect_unpack("unsupported_format", tmp_path, b"data", filename, shown, ".glb", ".zip")


def test_single_file_with_a_root_file_is_a_client_error(tmp_path):
    expect_unpack(
        "root_file_missing",
        tmp_path,
        glb_bytes(tmp_path),
        "model.glb",
        "other.glb",
        "not a .zip",
        root_file="other.glb",
    )


def test_single_file_is_linked_or_copied_under_its_sanitised_name(tmp_path):
    data = glb_bytes(tmp_path)
    path = upload(tmp_path, data)
    path.chmod(0o644)
    inspect_upload(path, "C:\\fakepath\\My Model.GLB")
    out = unpack_upload(path, "C:\\fakepath\\My Model.GLB", tmp_path / "jobs" / "a1")
    assert out == UnpackedAsset(
        root=tmp_path / "jobs" / "a1",
        entry=tmp_path / "jobs" / "a1" / "My Model.GLB",
        files=1,
        unpacked_bytes=len(data),
    )
    assert out.entry.samefile(path), "a 0o644 upload on the same filesystem is hard-linked, not copied"
    assert load_asset(out.entry, asset_root=out.root).scene.triangle_count == 2


@pytest.mark.parametrize("why", ["private upload", "other filesystem"])
def test_single_file_is_copied_0o644_when_a_link_would_not_do(tmp_path, monkeypatch, why):
    data = glb_bytes(tmp_path)
    path = upload(tmp_path, data)
    path.chmod(0o644)
    if why == "private upload":
        path.chmod(0o600)  # a link would share this mode, and the worker might not read it
    else:

        def no_link(*args, **kwargs):
            raise OSError(18, "Invalid cross-device link")

        monkeypatch.setattr(os, "link", no_link)
    out = unpack_upload(path, "m.glb", tmp_path / "a")
    assert out.entry.read_bytes() == data and not out.entry.samefile(path)
    assert stat.S_IMODE(out.entry.stat().st_mode) == 0o644


@pytest.mark.parametrize(
    "raw, clean",
    [
        ("../../etc/x.glb", "x.glb"),
        (".hidden.glb", "hidden.glb"),
        (".glb", "asset.glb"),
        ("a\x00b\nc.obj", "abc.obj"),
        ("x" * 300 + ".usdz", "x" * 250 + ".usdz"),
    ],
)
def test_sanitise_filename(raw, clean):
    assert sanitise_filename(raw) == clean


def test_destination_must_be_empty(tmp_path):
    path = upload(tmp_path, glb_bytes(tmp_path))
    taken = tmp_path / "taken"
    taken.mkdir()
    (taken / "old.txt").write_text("x")
    with pytest.raises(FileExistsError, match="not an empty folder"):
        unpack_upload(path, "m.glb", taken)
    (taken / "old.txt").unlink()
    assert unpack_upload(path, "m.glb", taken).entry == taken / "m.glb"  # an empty folder is fine


def test_upload_that_is_a_symlink_is_refused(tmp_path):
    real = upload(tmp_path, glb_bytes(tmp_path), "real.glb")
    link = tmp_path / "link.bin"
    link.symlink_to(real)
    expect("unreadable", inspect_upload, link, "m.glb", needles=("not a regular file",))


# --- content sniffing -------------------------------------------------------------------------------------------


def test_truncated_glb_from_trimesh(tmp_path):
    good = trimesh.creation.box().export(file_type="glb")
    err = expect_unpack(
        "truncated", tmp_path, good[: len(good) * 6 // 10], "box.glb", "truncated GLB", f"declares {len(good)} bytes"
    )
    assert err.source == "box.glb"


def test_truncated_glb_whose_header_length_was_rewritten(tmp_path):
    good = glb_bytes(tmp_path)
    cut = good[:-16]
    cut = patch(cut, 8, "<I", len(cut))  # the total now agrees with the file; the BIN chunk's own length does not
    expect_unpack("truncated", tmp_path, cut, "quad.glb", "chunk 1", "declares")


def test_png_renamed_glb(tmp_path):
    expect_unpack("not_an_asset", tmp_path, png_bytes(quadrant_image(8)), "photo.glb", "PNG image", "GLB")


def test_text_named_glb(tmp_path):
    expect_unpack("not_an_asset", tmp_path, b"hello, this is not a mesh\n", "notes.glb", "text", "GLB")


def test_glb_named_usdc_asks_for_a_rename(tmp_path):
    expect_unpack("unreadable", tmp_path, glb_bytes(tmp_path), "model.usdc", "GLB", "USDC", "rename")


def test_usdc_without_magic(tmp_path):
    expect_unpack("unreadable", tmp_path, os.urandom(200), "scene.usdc", "PXR-USDC", "unrecognised content")


def test_truncated_usdc(tmp_path):
    fake = b"PXR-USDC" + bytes([0, 8, 0, 0, 0, 0, 0, 0]) + struct.pack("<q", 5000) + bytes(200)
    expect_unpack("truncated", tmp_path, fake, "scene.usdc", "table of contents is at byte 5000", "224 bytes")


def test_usd_extension_accepts_text_and_binary_and_nothing_else(tmp_path):
    sniff_asset(upload(tmp_path, usda_bytes(), "a.usd"))
    expect("unreadable", sniff_asset, upload(tmp_path, b"\x01\x02garbage", "b.usd"), needles=("USD file",))


def test_truncated_gltf_json(tmp_path):
    text = write_gltf(tmp_path / "q.gltf", QUAD_POSITIONS, QUAD_INDICES).read_bytes()
    expect_unpack("truncated", tmp_path, text[: len(text) // 2], "q.gltf", "cut off")


def test_json_that_is_not_gltf(tmp_path):
    expect_unpack("not_an_asset", tmp_path, b'{"name": "package.json"}', "q.gltf", "not a glTF document")


def test_truncated_binary_stl(tmp_path):
    stl = bytes(80) + struct.pack("<I", 10) + bytes(50 * 4)
    expect_unpack("truncated", tmp_path, stl, "part.stl", "10 triangles", "584 bytes")


def test_ascii_stl_without_endsolid(tmp_path):
    expect_unpack("truncated", tmp_path, b"solid part\nfacet normal 0 0 1\n outer loop\n", "part.stl", "endsolid")


def test_ply_header_without_end(tmp_path):
    expect_unpack("truncated", tmp_path, b"ply\nformat ascii 1.0\nelement vertex 3\n", "cloud.ply", "end_header")


def test_binary_obj(tmp_path):
    expect_unpack("not_an_asset", tmp_path, b"\x1f\x8b\x08\x00" + os.urandom(64), "mesh.obj", "gzip", "OBJ")


def test_sniff_asset_accepts_valid_files_and_names_unknown_types(tmp_path):
    for name, data in [
        ("q.glb", glb_bytes(tmp_path)),
        ("q.usda", usda_bytes()),
        ("m.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"),
        ("t.stl", b"solid t\nfacet normal 0 0 1\nendfacet\nendsolid t\n"),
        ("b.stl", bytes(80) + struct.pack("<I", 1) + bytes(50)),
        ("p.ply", b"ply\nformat ascii 1.0\nend_header\n"),
    ]:
        sniff_asset(upload(tmp_path, data, name))
    expect("unsupported_format", sniff_asset, upload(tmp_path, b"x", "model.fbx"), needles=(".fbx",))
    expect("empty", sniff_asset, upload(tmp_path, b"", "e.obj"), needles=("empty",))


# --- usdz: an asset, sniffed as a package, never unpacked -------------------------------------------------------


def usdz_bytes(members: list[Member], compression: int = zipfile.ZIP_STORED) -> bytes:
    return zip_bytes(members, compression)


def test_valid_usdz_is_kept_whole(tmp_path):
    data = usdz_bytes([("root.usda", usda_bytes()), ("tex/a.png", png_bytes(quadrant_image(4)))])
    path = upload(tmp_path, data)
    inspect_upload(path, "kit.usdz")
    out = unpack_upload(path, "kit.usdz", tmp_path / "a")
    assert (out.entry, out.files, out.unpacked_bytes) == (tmp_path / "a" / "kit.usdz", 1, len(data))
    assert sorted(p.name for p in out.root.iterdir()) == ["kit.usdz"]


def test_usdz_that_is_not_a_zip(tmp_path):
    expect_unpack("not_an_asset", tmp_path, png_bytes(quadrant_image(4)), "kit.usdz", "PNG image", "USDZ")


def test_truncated_usdz(tmp_path):
    data = usdz_bytes([("root.usda", usda_bytes() * 20)])
    expect_unpack("truncated", tmp_path, data[: len(data) // 2], "kit.usdz", "end-of-archive record")


def test_usdz_member_escaping(tmp_path):
    data = usdz_bytes([("root.usda", usda_bytes()), ("../../evil.usda", usda_bytes())])
    err = expect_unpack("unsafe_archive", tmp_path, data, "kit.usdz", "'../../evil.usda'", "'..'")
    assert err.where == "../../evil.usda"


def test_usdz_symlink_member(tmp_path):
    data = usdz_bytes([("root.usda", usda_bytes()), member("tex.png", stat.S_IFLNK | 0o777, b"/etc/passwd")])
    expect_unpack("unsafe_archive", tmp_path, data, "kit.usdz", "'tex.png'", "symbolic link")


def test_usdz_with_compressed_member(tmp_path):
    data = usdz_bytes([("root.usda", usda_bytes())], zipfile.ZIP_DEFLATED)
    expect_unpack("unreadable", tmp_path, data, "kit.usdz", "'root.usda'", "compressed", "uncompressed")


def test_usdz_must_start_with_a_layer(tmp_path):
    data = usdz_bytes([("tex.png", png_bytes(quadrant_image(4))), ("root.usda", usda_bytes())])
    expect_unpack("not_an_asset", tmp_path, data, "kit.usdz", "'tex.png'", "begin with its USD layer")


def test_usdz_layer_with_wrong_content(tmp_path):
    data = usdz_bytes([("root.usdc", b"#usda 1.0\n")])
    expect_unpack("unreadable", tmp_path, data, "kit.usdz", "'root.usdc'", "not a USDC layer")


# --- zip: names -------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "name, reason",
    [
        ("../evil.glb", "'..'"),
        ("models/../../evil.glb", "'..'"),
        ("..\\..\\evil.glb", "'..'"),
        ("/etc/cron.d/evil.glb", "absolute path"),
        ("\\\\server\\share\\evil.glb", "absolute path"),
        ("C:\\Windows\\evil.glb", "drive letter"),
        ("c:evil.glb", "drive letter"),
        ("bad\x07name.glb", "control"),
    ],
)
def test_zip_slip(tmp_path, name, reason):
    data = zip_bytes([("model.glb", glb_bytes(tmp_path)), (name, b"owned")])
    err = expect_unpack("unsafe_archive", tmp_path, data, "kit.zip", repr(name), reason)
    assert err.where == name and err.source == "kit.zip"
    assert not (tmp_path / "evil.glb").exists()


def test_backslash_separators_that_stay_inside_are_folders(tmp_path):
    gltf = write_gltf(tmp_path / "q.gltf", QUAD_POSITIONS, QUAD_INDICES, buffer_uri="buf.bin")
    doc = gltf.read_text().replace('"uri": "buf.bin"', '"uri": "sub/buf.bin"')
    data = zip_bytes([("q.gltf", doc.encode()), ("sub\\buf.bin", (tmp_path / "buf.bin").read_bytes())])
    out = unpack_upload(upload(tmp_path, data), "kit.zip", tmp_path / "a")
    assert (out.root / "sub" / "buf.bin").is_file()
    assert load_asset(out.entry, asset_root=out.root).scene.triangle_count == 2


@pytest.mark.parametrize(
    "mode, what",
    [
        (stat.S_IFLNK | 0o777, "symbolic link"),
        (stat.S_IFIFO | 0o644, "FIFO"),
        (stat.S_IFCHR | 0o644, "character device"),
        (stat.S_IFBLK | 0o644, "block device"),
    ],
)
def test_non_regular_members(tmp_path, mode, what):
    data = zip_bytes([("model.glb", glb_bytes(tmp_path)), member("textures/albedo.png", mode, b"/etc/shadow")])
    expect_unpack("unsafe_archive", tmp_path, data, "kit.zip", "'textures/albedo.png'", what)


def test_duplicate_member_names(tmp_path):
    glb = glb_bytes(tmp_path)
    data = zip_bytes([("model.glb", glb), ("tex/a.png", b"1"), ("tex/a.png", b"2")])
    expect_unpack("unsafe_archive", tmp_path, data, "kit.zip", "'tex/a.png'", "twice")


def test_duplicates_after_separator_normalisation(tmp_path):
    data = zip_bytes([("model.glb", glb_bytes(tmp_path)), ("tex/a.png", b"1"), ("tex\\a.png", b"2")])
    expect_unpack("unsafe_archive", tmp_path, data, "kit.zip", "'tex\\\\a.png'", "twice", "'tex/a.png'")


def test_member_that_is_both_file_and_folder(tmp_path):
    data = zip_bytes([("model.glb", glb_bytes(tmp_path)), ("tex", b"file"), ("tex/a.png", b"png")])
    expect_unpack("unsafe_archive", tmp_path, data, "kit.zip", "'tex/a.png'", "'tex'", "also has it as a file")


def test_path_too_deep(tmp_path):
    name = "/".join(["d"] * 40) + "/model.glb"
    expect_unpack(
        "path_too_long", tmp_path, zip_bytes([(name, glb_bytes(tmp_path))]), "kit.zip", "41 levels deep", "limit of 32"
    )


def test_path_too_long(tmp_path):
    name = "folder/" + "x" * 60 + ".glb"
    expect_unpack(
        "path_too_long",
        tmp_path,
        zip_bytes([(name, glb_bytes(tmp_path))]),
        "kit.zip",
        "71-character path",
        "limit of 50",
        limits=PackageLimits(max_path_length=50),
    )


def test_path_component_longer_than_a_file_name(tmp_path):
    expect_unpack(
        "path_too_long",
        tmp_path,
        zip_bytes([("y" * 300 + ".glb", glb_bytes(tmp_path))]),
        "kit.zip",
        "longer than 255 bytes",
    )


def test_too_many_files(tmp_path):
    members = [("model.glb", glb_bytes(tmp_path))] + [(f"tex/{i}.png", b"x") for i in range(5)]
    expect_unpack(
        "too_many_files",
        tmp_path,
        zip_bytes(members),
        "kit.zip",
        "6 members",
        "limit of 5",
        limits=PackageLimits(max_files=5),
    )


def test_encrypted_member(tmp_path):
    data = zip_bytes([("model.glb", glb_bytes(tmp_path)), ("secret.bin", b"payload")])
    data = patch_member(data, 1, local=(6, "<H"), central=(8, "<H"), value=0x1)  # general-purpose bit 0
    expect_unpack("encrypted", tmp_path, data, "kit.zip", "'secret.bin'", "encrypted")


def test_unsupported_compression_method(tmp_path):
    data = zip_bytes([("model.glb", glb_bytes(tmp_path)), ("buf.bin", b"data" * 10)])
    data = patch_member(data, 1, local=(8, "<H"), central=(10, "<H"), value=9)  # Deflate64
    expect_unpack("unsupported_format", tmp_path, data, "kit.zip", "'buf.bin'", "compression method 9")


# --- zip: bombs -------------------------------------------------------------------------------------------------


def test_bomb_by_member_compression_ratio(tmp_path):
    data = zip_bytes([("model.glb", glb_bytes(tmp_path)), ("buf.bin", bytes(4 << 20))])
    expect_unpack("archive_bomb", tmp_path, data, "kit.zip", "'buf.bin'", "compression ratio", "limit of 200")


def test_bomb_by_overall_compression_ratio(tmp_path):
    # Each member stays under the ratio grace size; together they still inflate 1000-fold.
    members = [("model.glb", glb_bytes(tmp_path))] + [(f"pad/{i}.bin", bytes(512 << 10)) for i in range(8)]
    expect_unpack("archive_bomb", tmp_path, zip_bytes(members), "kit.zip", "the archive declares", "compression ratio")


def test_small_compressible_members_are_not_bombs(tmp_path):
    data = zip_bytes([("model.glb", glb_bytes(tmp_path)), ("zeros.bin", bytes(64 << 10))])
    assert unpack_upload(upload(tmp_path, data), "kit.zip", tmp_path / "a").files == 2


def test_declared_size_over_the_unpacked_limit(tmp_path):
    data = zip_bytes([("model.glb", glb_bytes(tmp_path)), ("buf.bin", os.urandom(5000))], zipfile.ZIP_STORED)
    expect_unpack(
        "too_large",
        tmp_path,
        data,
        "kit.zip",
        "'buf.bin'",
        "declares 5000 bytes",
        limits=PackageLimits(max_unpacked_bytes=4000),
    )
    data = zip_bytes([("model.glb", glb_bytes(tmp_path)), ("a.bin", os.urandom(2000)), ("b.bin", os.urandom(2000))])
    expect_unpack(
        "too_large",
        tmp_path,
        data,
        "kit.zip",
        "the archive declares",
        "3 files",
        limits=PackageLimits(max_unpacked_bytes=4000),
    )


def test_bomb_whose_headers_lie_about_the_size(tmp_path):
    data = zip_bytes([("model.glb", glb_bytes(tmp_path)), ("buf.bin", bytes(3 << 20))])
    # Both headers now claim 1000 bytes: ratio and totals look harmless, only counting while extracting can tell.
    data = patch_member(data, 1, local=(22, "<I"), central=(24, "<I"), value=1000)
    path = upload(tmp_path, data)
    inspect_upload(path, "kit.zip")  # the lie passes every check that reads headers only
    out = tmp_path / "jobs"
    out.mkdir()
    expect(
        "archive_bomb",
        unpack_upload,
        path,
        "kit.zip",
        out / "a",
        needles=("'buf.bin'", "past the 1000 bytes its header declares"),
    )
    assert list(out.iterdir()) == []


def test_overlapping_members(tmp_path):
    data = zip_bytes([("model.glb", glb_bytes(tmp_path)), ("copy.glb", b"x" * 100)])
    data = patch_member(data, 1, central=(42, "<I"), value=0)  # the second entry points at the first's data
    expect_unpack("archive_bomb", tmp_path, data, "kit.zip", "'model.glb'", "'copy.glb'", "overlap")


# --- zip: corruption --------------------------------------------------------------------------------------------


def test_truncated_zip(tmp_path):
    data = zip_bytes([("model.glb", glb_bytes(tmp_path)), ("buf.bin", os.urandom(4000))])
    expect_unpack("truncated", tmp_path, data[: len(data) // 2], "kit.zip", "end-of-archive record", "cut off")


def test_zip_that_is_an_image(tmp_path):
    expect_unpack("not_an_asset", tmp_path, png_bytes(quadrant_image(4)), "kit.zip", "PNG image", "ZIP archive")


def test_member_with_bad_crc(tmp_path):
    data = zip_bytes([("model.glb", glb_bytes(tmp_path)), ("buf.bin", os.urandom(4000))])
    data = patch_member(data, 1, local=(14, "<I"), central=(16, "<I"), value=0xDEADBEEF)
    expect_unpack("unreadable", tmp_path, data, "kit.zip", "'buf.bin'", "CRC", inspect_too=False)


def test_empty_archive(tmp_path):
    expect_unpack("empty", tmp_path, zip_bytes([("just/a/folder/", b"")]), "kit.zip", "no files")


# --- zip: choosing the root file --------------------------------------------------------------------------------


def test_single_asset_is_picked_automatically(tmp_path):
    data = zip_bytes(
        [
            ("./", b""),
            ("kit/", b""),
            ("kit/model.glb", glb_bytes(tmp_path)),
            ("kit/readme.txt", b"hi"),
            ("__MACOSX/kit/._model.glb", b"\x00\x05\x16\x07"),
        ]
    )
    out = unpack_upload(upload(tmp_path, data), "kit.zip", tmp_path / "a")
    assert out.entry == tmp_path / "a" / "kit" / "model.glb"
    assert out.files == 3


def test_several_assets_need_a_root_file(tmp_path):
    glb = glb_bytes(tmp_path)
    data = zip_bytes([("car.glb", glb), ("wheel.glb", glb)])
    expect_unpack(
        "root_file_ambiguous", tmp_path, data, "kit.zip", "2 asset files", "'car.glb'", "'wheel.glb'", "root_file"
    )
    out = unpack_upload(upload(tmp_path, data), "kit.zip", tmp_path / "a", root_file="wheel.glb")
    assert out.entry.name == "wheel.glb"


def test_root_file_missing(tmp_path):
    data = zip_bytes([("models/Car.glb", glb_bytes(tmp_path))])
    err = expect_unpack(
        "root_file_missing",
        tmp_path,
        data,
        "kit.zip",
        "'models/car.glb'",
        "not in the archive",
        "did you mean 'models/Car.glb'",
        root_file="models/car.glb",
    )
    assert err.where == "models/car.glb"
    expect_unpack("root_file_missing", tmp_path, data, "kit.zip", "is a folder", root_file="models")
    expect_unpack("root_file_missing", tmp_path, data, "kit.zip", "'..'", root_file="../x.glb")


def test_root_file_that_is_not_an_asset(tmp_path):
    data = zip_bytes([("model.glb", glb_bytes(tmp_path)), ("tex.png", png_bytes(quadrant_image(4)))])
    expect_unpack("not_an_asset", tmp_path, data, "kit.zip", "'tex.png'", "not an asset file", root_file="tex.png")


def test_archive_without_an_asset(tmp_path):
    data = zip_bytes([("readme.txt", b"hi"), ("tex.png", png_bytes(quadrant_image(4)))])
    expect_unpack("not_an_asset", tmp_path, data, "kit.zip", "no asset file", "'readme.txt'", "'tex.png'")


def test_root_file_content_is_sniffed_after_extraction(tmp_path):
    data = zip_bytes([("model.glb", png_bytes(quadrant_image(4)))])
    err = expect_unpack("not_an_asset", tmp_path, data, "kit.zip", "'model.glb'", "PNG image", inspect_too=False)
    assert err.where == "model.glb"


# --- zip: end to end through load_asset ---------------------------------------------------------------------------


def test_gltf_with_external_buffer_and_texture_unpacks_and_imports(tmp_path):
    src = tmp_path / "src"
    (src / "textures").mkdir(parents=True)
    (src / "textures" / "albedo.png").write_bytes(png_bytes(quadrant_image(8)))
    write_gltf(
        src / "car.gltf",
        QUAD_POSITIONS,
        QUAD_INDICES,
        uvs=[(0, 0), (1, 0), (1, 1), (0, 1)],
        image_uri="textures/albedo.png",
        buffer_uri="car.bin",
    )
    members = [("car/", b"")] + [
        (f"car/{p.relative_to(src).as_posix()}", p.read_bytes()) for p in sorted(src.rglob("*")) if p.is_file()
    ]
    path = upload(tmp_path, zip_bytes(members))
    inspect_upload(path, "car.zip", "car/car.gltf")
    out = unpack_upload(path, "car.zip", tmp_path / "jobs" / "42", root_file="car/car.gltf")

    assert out.entry == out.root / "car" / "car.gltf" and out.files == 3
    assert out.unpacked_bytes == sum(len(d) for _, d in members)
    assert all(stat.S_IMODE(p.lstat().st_mode) == 0o644 for p in out.root.rglob("*") if p.is_file())
    assert all(stat.S_IMODE(p.lstat().st_mode) == 0o755 for p in [out.root, *out.root.rglob("*")] if p.is_dir())
    assert [p.name for p in out.root.parent.iterdir()] == ["42"], "no temporary folder may be left next to dest"

    asset = load_asset(out.entry, asset_root=out.root)
    assert asset.scene.triangle_count == 2
    assert asset.report.missing_textures == [] and len(asset.report.textures) == 1


def test_reference_outside_the_archive_is_stopped_by_the_import(tmp_path):
    gltf = write_gltf(tmp_path / "q.gltf", QUAD_POSITIONS, QUAD_INDICES, buffer_uri="q.bin")
    doc = gltf.read_text().replace('"uri": "q.bin"', '"uri": "../outside.bin"')
    data = zip_bytes([("q.gltf", doc.encode())])
    (tmp_path / "jobs").mkdir()
    (tmp_path / "jobs" / "outside.bin").write_bytes((tmp_path / "q.bin").read_bytes())  # it exists, one level up

    out = unpack_upload(upload(tmp_path, data), "kit.zip", tmp_path / "jobs" / "a")  # names inside the zip are fine
    with pytest.raises(AssetError) as info:
        load_asset(out.entry, asset_root=out.root)
    assert info.value.code == "outside_reference", str(info.value)
    assert "outside.bin" in info.value.message


# --- API details ------------------------------------------------------------------------------------------------


def test_inspect_does_not_extract(tmp_path):
    path = upload(tmp_path, zip_bytes([("model.glb", glb_bytes(tmp_path))]))
    before = sorted(tmp_path.rglob("*"))
    inspect_upload(path, "kit.zip")
    assert sorted(tmp_path.rglob("*")) == before


def test_limits_are_validated():
    with pytest.raises(ValueError, match="max_files"):
        PackageLimits(max_files=0)
    with pytest.raises(ValueError, match="max_compression_ratio"):
        PackageLimits(max_compression_ratio=0.5)


def test_package_error_is_an_asset_error_with_stable_codes():
    new = {
        "not_an_asset",
        "truncated",
        "unsafe_archive",
        "archive_bomb",
        "too_many_files",
        "path_too_long",
        "encrypted",
        "root_file_missing",
        "root_file_ambiguous",
    }
    assert new <= errors.ALL_CODES
    err = PackageError("archive_bomb", "boom", source="kit.zip", where="buf.bin")
    assert isinstance(err, AssetError) and err.to_dict()["where"] == "buf.bin"
