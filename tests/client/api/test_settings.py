"""Where the client finds server and token: arguments, then environment, then the config file's profile."""

from __future__ import annotations

import pytest

from nbvh.client.api.settings import DEFAULT_SERVER, ClientSettings
from nbvh.client.api.upload import make_spec, prepare_upload, request_stream
from nbvh.proto.nbvh.v1 import service_pb2 as pb


@pytest.fixture
def clean_env(monkeypatch, tmp_path):
    for name in ("NBVH_SERVER", "NBVH_TOKEN", "NBVH_PROFILE", "NBVH_CA_FILE"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("NBVH_CONFIG", str(tmp_path / "config.toml"))
    return tmp_path / "config.toml"


def test_precedence(clean_env, monkeypatch, tmp_path):
    assert ClientSettings.resolve() == ClientSettings(DEFAULT_SERVER, "", "")
    secret = tmp_path / "token"
    secret.write_text("nbvh_from_file\n")
    clean_env.write_text(
        f'[default]\nserver = "farm:1"\ntoken = "nbvh_cfg"\n'
        f'[staging]\nserver = "grpcs://stage:443"\ntoken_file = "{secret}"\n'
    )
    assert ClientSettings.resolve() == ClientSettings("farm:1", "nbvh_cfg", "")
    staging = ClientSettings.resolve(profile="staging")
    assert staging.token == "nbvh_from_file" and staging.tls and staging.target == "stage:443"
    monkeypatch.setenv("NBVH_PROFILE", "staging")
    assert ClientSettings.resolve().server == "grpcs://stage:443"
    monkeypatch.setenv("NBVH_SERVER", "env:2")
    monkeypatch.setenv("NBVH_TOKEN", "nbvh_env")
    assert ClientSettings.resolve() == ClientSettings("env:2", "nbvh_env", "")
    assert ClientSettings.resolve("arg:3", "nbvh_arg") == ClientSettings("arg:3", "nbvh_arg", "")
    assert ClientSettings("grpc://h:1/").target == "h:1" and not ClientSettings("grpc://h:1").tls


def test_bad_config_file_is_named(clean_env):
    clean_env.write_text("[default\nserver=")
    with pytest.raises(ValueError, match=r"config\.toml: not valid TOML"):
        ClientSettings.resolve()


def test_spec_and_upload_stream(tmp_path):
    spec = make_spec(preset="tiny", steps=5, labels={"a": "b"}, device="gpu", name="n")
    assert (spec.preset, spec.steps, dict(spec.labels), spec.device, spec.display_name) == (
        "tiny",
        5,
        {"a": "b"},
        pb.DEVICE_GPU,
        "n",
    )
    with pytest.raises(ValueError, match="device"):
        make_spec(device="tpu")
    asset = tmp_path / "a.obj"
    asset.write_bytes(b"v 0 0 0\n" * 200_000)
    with prepare_upload(asset) as upload:
        messages = list(request_stream(upload, spec, chunk_bytes=1 << 20))
    assert messages[0].header.size == asset.stat().st_size and len(messages[0].header.sha256) == 64
    assert b"".join(m.chunk for m in messages[1:]) == asset.read_bytes()
    folder = tmp_path / "kit"
    (folder / "sub").mkdir(parents=True)
    (folder / "sub" / "car.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    with pytest.raises(ValueError, match="root_file"):
        with prepare_upload(folder):
            pass
    import zipfile

    with prepare_upload(folder, "sub/car.obj") as upload:
        assert upload.filename == "kit.zip" and upload.root_file == "sub/car.obj"
        assert zipfile.ZipFile(upload.path).namelist() == ["sub/car.obj"]
