"""nbvh.worker.fidelity.exr_io: multi-channel float EXR round trips and the channel-naming convention."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import OpenEXR
import pytest

from nbvh.worker.fidelity.exr_io import COMPRESSIONS, read_exr, read_exr_header, write_exr

H, W = 5, 7


def _channels() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.5, 3.0, (H, W)).astype(np.float32)
    depth[0, :3] = np.inf
    depth[1, 1] = np.nan
    depth[2, 2] = -np.inf
    normal = rng.standard_normal((H, W, 3)).astype(np.float32)
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    return {
        "ref.depth": depth,
        "ref.normal": normal,
        "ref.albedo": rng.uniform(0, 1, (H, W, 3)).astype(np.float32),
        "ref.shaded": rng.uniform(0, 4, (H, W, 3)),  # float64 -> stored as float32
        "ref.hit": depth < np.inf,  # bool -> 0.0 / 1.0
        "nbvh.flip": rng.uniform(0, 1, (H, W, 1)).astype(np.float32),  # (H, W, 1) -> one channel
        "nbvh.tiny": np.full((H, W), 1e-40, np.float32),  # denormal survives
    }


def _file_channels(path: Path) -> dict[str, OpenEXR.PixelType]:
    with OpenEXR.File(str(path), separate_channels=True) as f:
        return {name: ch.type() for name, ch in f.channels().items()}


def test_round_trip(tmp_path: Path) -> None:
    src = _channels()
    path = tmp_path / "view.exr"
    write_exr(path, src)
    back = read_exr(path)
    assert set(back) == set(src)
    for name, value in src.items():
        expected = np.asarray(value, np.float32)
        if expected.ndim == 3 and expected.shape[2] == 1:
            expected = expected[..., 0]
        assert back[name].dtype == np.float32, name
        assert back[name].shape == expected.shape, name
        np.testing.assert_array_equal(back[name], expected, err_msg=name)  # exact, nan == nan
    d = back["ref.depth"]
    assert np.isposinf(d[0, :3]).all() and np.isnan(d[1, 1]) and np.isneginf(d[2, 2])
    np.testing.assert_array_equal(back["ref.hit"], src["ref.hit"].astype(np.float32))


def test_channel_names_in_file(tmp_path: Path) -> None:
    path = tmp_path / "view.exr"
    write_exr(path, _channels())
    chans = _file_channels(path)
    assert set(chans) == {
        "ref.depth",
        "ref.hit",
        "nbvh.flip",
        "nbvh.tiny",
        "ref.normal.X",
        "ref.normal.Y",
        "ref.normal.Z",  # vectors -> XYZ
        "ref.albedo.R",
        "ref.albedo.G",
        "ref.albedo.B",  # colour -> RGB
        "ref.shaded.R",
        "ref.shaded.G",
        "ref.shaded.B",
    }
    assert set(chans.values()) == {OpenEXR.FLOAT}
    flat = read_exr(path, group=False)
    assert set(flat) == set(chans)
    np.testing.assert_array_equal(flat["ref.normal.Y"], _channels()["ref.normal"][..., 1])
    np.testing.assert_array_equal(flat["ref.albedo.B"], _channels()["ref.albedo"][..., 2])
    with OpenEXR.File(str(path)) as f:  # (the header dict is emptied when the file closes)
        hdr = f.header()
        assert hdr["type"] == OpenEXR.scanlineimage and "tiles" not in hdr
        assert hdr["compression"] == OpenEXR.ZIP_COMPRESSION


def test_four_and_two_component_layouts_and_vectors_override(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    src = {
        "rgba": rng.random((H, W, 4)),
        "cam.position": rng.random((H, W, 3)),
        "motion": rng.random((H, W, 2)),
        "custom": rng.random((H, W, 3)),
        "lower.NORMAL": rng.random((H, W, 3)),
    }
    path = tmp_path / "layouts.exr"
    write_exr(path, src, vectors=["custom"])
    assert set(_file_channels(path)) == {
        "rgba.R",
        "rgba.G",
        "rgba.B",
        "rgba.A",
        "cam.position.X",
        "cam.position.Y",
        "cam.position.Z",
        "motion.X",
        "motion.Y",
        "custom.X",
        "custom.Y",
        "custom.Z",
        "lower.NORMAL.X",
        "lower.NORMAL.Y",
        "lower.NORMAL.Z",
    }
    back = read_exr(path)
    assert set(back) == set(src)
    for name, value in src.items():
        np.testing.assert_array_equal(back[name], value.astype(np.float32), err_msg=name)


def test_grouping_only_complete_sets(tmp_path: Path) -> None:
    plane = np.arange(H * W, dtype=np.float32).reshape(H, W)
    src = {"a.R": plane, "a.G": plane + 1, "b.X": plane, "b.Z": plane, "R": plane, "G": plane, "B": plane}
    path = tmp_path / "flat.exr"
    write_exr(path, src)
    back = read_exr(path)
    # Incomplete sets (a.R a.G; b.X b.Z) and unprefixed R G B stay flat.
    assert set(back) == set(src)
    full = {"c.R": plane, "c.G": plane + 1, "c.B": plane + 2}
    write_exr(path, full)
    back = read_exr(path)
    assert list(back) == ["c"] and back["c"].shape == (H, W, 3)
    np.testing.assert_array_equal(back["c"][..., 2], plane + 2)


@pytest.mark.parametrize("compression", sorted(COMPRESSIONS))
def test_every_compression_is_lossless(tmp_path: Path, compression: str) -> None:
    src = _channels()
    path = tmp_path / f"{compression}.exr"
    write_exr(path, src, compression=compression)
    back = read_exr(path)
    np.testing.assert_array_equal(back["ref.depth"], src["ref.depth"])
    np.testing.assert_array_equal(back["ref.normal"], src["ref.normal"])


def test_attributes_overwrite_and_no_temp_files(tmp_path: Path) -> None:
    path = tmp_path / "v.exr"
    write_exr(path, {"z": np.zeros((H, W), np.float32)})
    write_exr(str(path), {"z": np.ones((H, W), np.float32)}, attributes={"comment": "nbvh view 3", "diag": 1.5})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["v.exr"]
    np.testing.assert_array_equal(read_exr(path)["z"], 1.0)
    hdr = read_exr_header(path)
    assert hdr["comment"] == "nbvh view 3" and hdr["diag"] == pytest.approx(1.5)


@pytest.mark.parametrize(
    "channels, kwargs, error",
    [
        ({}, {}, ValueError),
        ({"a": np.zeros((H, W)), "b": np.zeros((H, W + 1))}, {}, ValueError),  # sizes differ
        ({"a": np.zeros((H, W, 3)), "a.R": np.zeros((H, W))}, {}, ValueError),  # name collision after expansion
        ({"a": np.zeros((H, W, 2))}, {}, ValueError),  # 2-channel colour is undefined
        ({"a.normal": np.zeros((H, W, 5))}, {}, ValueError),
        ({"a": np.zeros(W)}, {}, ValueError),
        ({"a": np.zeros((0, W))}, {}, ValueError),
        ({"": np.zeros((H, W))}, {}, ValueError),
        ({"a": np.zeros((H, W), complex)}, {}, TypeError),
        ({"a": np.zeros((H, W))}, {"compression": "dwaa"}, ValueError),  # lossy: not offered
        ({"a": np.zeros((H, W))}, {"attributes": {"compression": "zip"}}, ValueError),
    ],
)
def test_write_rejects(tmp_path: Path, channels: dict, kwargs: dict, error: type[Exception]) -> None:
    path = tmp_path / "bad.exr"
    with pytest.raises(error):
        write_exr(path, channels, **kwargs)
    assert list(tmp_path.iterdir()) == []


def test_read_missing_file_raises(tmp_path: Path) -> None:
    with pytest.raises(RuntimeError, match=r"missing\.exr"):  # OpenEXR's error names the file
        read_exr(tmp_path / "missing.exr")
