"""JobSpec -> CompressConfig: every knob reaches the engine option it declares; the worker's command line trains
exactly what a service job with the same spec trains."""

import dataclasses

import pytest

from nbvh.client.api.upload import make_spec
from nbvh.proto.job_spec import BY_FIELD, KNOBS
from nbvh.proto.nbvh.v1 import service_pb2 as pb
from nbvh.worker.cli import build_parser, config_from_args
from nbvh.worker.engine.config import PRESETS, CompressConfig, preset
from nbvh.worker.jobs.spec import spec_to_config


def _option(config: CompressConfig, path: str):
    for part in path.split("."):
        config = getattr(config, part)
    return config


def test_the_contract_lists_the_engine_presets():
    assert set(BY_FIELD["preset"].choices) == set(PRESETS)


def test_every_knob_names_an_engine_option_of_its_type():
    config = preset("fast")
    for knob in KNOBS:
        if knob.config:
            value = _option(config, knob.config)
            assert isinstance(value, knob.kind) or (knob.kind is float and isinstance(value, (int, float))), knob


SET_ALL = dict(
    preset="tiny",
    max_bytes=1 << 20,
    target_flip=0.05,
    lods=2,
    nodes=31,
    table_log2=10,
    steps=7,
    seed=11,
    device="cpu",
    batch_size=2048,
    lr_decay_start=0.0,
    grid_precision="int8",
    mlp_precision="int8",
    point_normals=True,
)


def test_every_knob_reaches_its_option():
    assert set(SET_ALL) == set(BY_FIELD), "a new knob needs a value here"
    config = spec_to_config(make_spec(**SET_ALL), threads=3)
    got = {k.field: _option(config, k.config) for k in KNOBS if k.config}
    assert got == {**{k: v for k, v in SET_ALL.items() if k != "preset"}, "device": "cpu"}
    assert config.preset == "tiny" and config.train.threads == 3


def test_unset_knobs_keep_the_preset():
    assert spec_to_config(pb.JobSpec()) == preset("fast")
    assert spec_to_config(pb.JobSpec(preset="balanced")) == preset("balanced")
    gpu = spec_to_config(make_spec(device="gpu"))
    assert gpu.train.device == "cuda"


@pytest.mark.parametrize(
    "argv",
    [
        [],
        ["--preset", "tiny", "--steps", "9", "--lr-decay-start", "0", "--no-point-normals"],
        ["--table-log2", "12", "--batch", "4096", "--grid-precision", "fp16", "--max-bytes", "200000"],
    ],
)
def test_worker_command_line_trains_what_the_spec_trains(argv):
    args = build_parser().parse_args(["compress", "a.glb", "-o", "b.nbvh", *argv])
    values = {k.field: getattr(args, k.field) for k in KNOBS if k.field != "device"}
    assert config_from_args(args) == spec_to_config(make_spec(**values))


def test_worker_command_line_checks_ranges_at_parse_time(capsys):
    with pytest.raises(SystemExit) as exit_:
        build_parser().parse_args(["compress", "a.glb", "-o", "b.nbvh", "--nodes", "0"])
    assert exit_.value.code == 2 and "argument --nodes: must be in 1..4194304, got 0" in capsys.readouterr().err
    args = build_parser().parse_args(["compress", "a.glb", "-o", "b.nbvh", "--device", "cuda:1", "--threads", "2"])
    config = config_from_args(args)
    assert (config.train.device, config.train.threads) == ("cuda:1", 2)
    assert dataclasses.asdict(config)["preset"] == "fast"
