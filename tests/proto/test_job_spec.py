"""The JobSpec knobs as the contract declares them: validation messages, the builder's words, identity."""

import pytest

from nbvh.proto import job_spec
from nbvh.proto.job_spec import BY_FIELD, KNOBS, SpecError, set_fields, spec_key
from nbvh.proto.nbvh.v1 import service_pb2 as pb

# Its name and labels, then what the import reads and whether it trains: not knobs of the engine's configuration.
META_FIELDS = {"display_name", "labels", "variants", "dry_run", "subdivision", "subdivision_tolerance", "scene_mode"}


def test_every_jobspec_field_but_the_meta_fields_is_a_knob():
    fields = {f.name for f in pb.JobSpec.DESCRIPTOR.fields}
    assert {k.field for k in KNOBS} == fields - META_FIELDS
    assert all(k.doc for k in KNOBS), [k.field for k in KNOBS if not k.doc]
    assert all(k.config for k in KNOBS if k.field != "preset")
    flags = [k.flag for k in KNOBS]
    assert len(set(flags)) == len(flags) and BY_FIELD["batch_size"].flag == "batch"


@pytest.mark.parametrize(
    "spec, field, message",
    [
        (pb.JobSpec(lods=9), "lods", "must be in 1..7, got 9"),
        (pb.JobSpec(table_log2=30), "table_log2", "must be in 8..24, got 30"),
        (pb.JobSpec(target_flip=2.0), "target_flip", "must be in [0, 1), got 2"),
        (pb.JobSpec(target_flip=1.0), "target_flip", "must be in [0, 1), got 1"),
        (pb.JobSpec(max_bytes=10), "max_bytes", "at least 16384 bytes (a bundle's fixed overhead), got 10"),
        (pb.JobSpec(preset="x"), "preset", "unknown preset 'x'; choose one of tiny, fast, balanced, paper"),
        (pb.JobSpec(device=7), "device", "unknown device '7'; choose one of auto, cpu, gpu"),
        (pb.JobSpec(lr_decay_start=1.5), "lr_decay_start", "must be in [0, 1], got 1.5"),
        (pb.JobSpec(labels={"a b": "c"}), "labels", "label 'a b'"),
        (pb.JobSpec(display_name="x" * 1025), "display_name", "at most 1024 characters"),
        (pb.JobSpec(variants=["size"]), "variants", "expected SET=NAME (every prim with the set)"),
        (pb.JobSpec(variants=["a=b"] * 65), "variants", "at most 64 variant selections, got 65"),
        (pb.JobSpec(subdivision=9), "subdivision", "unknown subdivision 9; choose one of refine, cage"),
        (pb.JobSpec(subdivision_tolerance=0.5), "subdivision_tolerance", "must be in [1e-06, 0.1]"),
        (pb.JobSpec(subdivision_tolerance=-1e-3), "subdivision_tolerance", "got -0.001"),
    ],
)
def test_refused_values_name_their_field(spec, field, message):
    with pytest.raises(SpecError) as err:
        job_spec.validate(spec)
    assert err.value.field == field and message in err.value.description
    assert str(err.value).startswith(f"spec.{field}: ")


def test_zero_means_the_preset_and_is_not_range_checked():
    job_spec.validate(pb.JobSpec())  # every knob at zero: lods 0 is not "below 1"
    job_spec.validate(pb.JobSpec(lr_decay_start=0.0, point_normals=False, lods=7, target_flip=0.99))


def test_builder_takes_words_and_keeps_what_it_is_not_given():
    base = pb.JobSpec(steps=5, preset="tiny")
    spec = pb.JobSpec()
    spec.CopyFrom(base)
    set_fields(
        spec,
        dict(
            device="cuda",
            grid_precision="INT8",
            mlp_precision="fp16",
            point_normals=False,
            lr_decay_start=0.0,
            steps=0,
            nodes=None,
            seed=3,
        ),
    )
    assert (spec.steps, spec.preset, spec.device, spec.grid_precision, spec.mlp_precision, spec.seed) == (
        5,
        "tiny",
        pb.DEVICE_GPU,
        pb.PRECISION_INT8,
        pb.PRECISION_FP16,
        3,
    )
    assert spec.HasField("point_normals") and not spec.point_normals
    assert spec.HasField("lr_decay_start") and spec.lr_decay_start == 0.0
    set_fields(spec, dict(device="auto"))
    assert spec.device == pb.DEVICE_UNSPECIFIED
    with pytest.raises(SpecError, match=r"spec\.device: unknown device 'tpu'"):
        set_fields(spec, dict(device="tpu"))
    set_fields(spec, dict(lods=8, preset="huge"))  # ranges and choices are the server's to check
    with pytest.raises(SpecError, match=r"spec.preset: unknown preset 'huge'"):
        job_spec.validate(spec)
    with pytest.raises(TypeError, match="no knob 'bogus'"):
        set_fields(spec, dict(bogus=1))


def test_knob_values_read_back_as_words():
    spec = pb.JobSpec(device=pb.DEVICE_GPU, grid_precision=pb.PRECISION_INT8)
    assert BY_FIELD["device"].value(spec) == "gpu" and BY_FIELD["device"].config_value(spec) == "cuda"
    assert BY_FIELD["grid_precision"].config_value(spec) == "int8"


def test_spec_key_ignores_name_and_labels_and_names_the_default_preset():
    named = pb.JobSpec(preset="fast", display_name="x", labels={"a": "b"})
    assert spec_key(named) == spec_key(pb.JobSpec()) != spec_key(pb.JobSpec(steps=3))
    # presence: an explicit "no point normals" is another bundle than the preset's choice
    assert spec_key(pb.JobSpec(point_normals=False)) != spec_key(pb.JobSpec())


def test_variants_are_part_of_what_a_spec_builds_in_order():
    plain = spec_key(pb.JobSpec())
    one = spec_key(pb.JobSpec(variants=["size=big"]))
    assert one != plain
    assert spec_key(pb.JobSpec(variants=["a=1", "a=2"])) != spec_key(pb.JobSpec(variants=["a=2", "a=1"]))
