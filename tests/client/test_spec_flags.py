"""The knob flags both command lines take (nbvh submit, nbvh-worker compress) come from one declaration."""

import argparse

import pytest

from nbvh.client.spec_flags import add_knob_flags, knob_values
from nbvh.proto.job_spec import KNOBS


def _parser(check_ranges: bool) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="t", exit_on_error=True)
    add_knob_flags(p, check_ranges=check_ranges)
    return p


def test_flags_carry_the_declared_help_and_choices():
    actions = {a.dest: a for a in _parser(True)._actions}
    for knob in KNOBS:
        action = actions[knob.field]
        assert action.help == knob.doc and action.option_strings[0] == f"--{knob.flag}"
        assert action.default is None
        if knob.choices:
            assert tuple(action.choices) == knob.choices


def test_ranges_checked_only_where_asked(capsys):
    with pytest.raises(SystemExit):
        _parser(True).parse_args(["--lods", "9"])
    assert "argument --lods: must be in 1..7, got 9" in capsys.readouterr().err
    assert _parser(False).parse_args(["--lods", "9"]).lods == 9  # a client leaves ranges to the server


def test_values_by_field_name():
    args = _parser(False).parse_args(["--batch", "512", "--no-point-normals", "--device", "gpu"])
    values = knob_values(args)
    assert (values["batch_size"], values["point_normals"], values["device"], values["nodes"]) == (
        512,
        False,
        "gpu",
        None,
    )


def test_variant_flag_repeats_in_order_and_checks_its_syntax(capsys):
    from nbvh.client.api.upload import make_spec
    from nbvh.client.spec_flags import add_variant_flag

    p = argparse.ArgumentParser(prog="t")
    add_variant_flag(p)
    assert p.parse_args([]).variants == []
    args = p.parse_args(["--variant", "size=big", "--variant", "/Kit/Chair{look=red}"])
    assert args.variants == ["size=big", "/Kit/Chair{look=red}"]
    spec = make_spec(make_spec(variants=["size=small"]), variants=args.variants)
    assert list(spec.variants) == ["size=small", "size=big", "/Kit/Chair{look=red}"]  # the later ones win
    with pytest.raises(SystemExit):
        p.parse_args(["--variant", "/Kit/Chair"])
    assert "argument --variant: variant selection '/Kit/Chair': expected SET=NAME" in capsys.readouterr().err


def test_import_flags_build_the_spec_fields(capsys):
    from nbvh.client.api.upload import make_spec
    from nbvh.client.spec_flags import add_import_flags, import_values
    from nbvh.proto.nbvh.v1 import service_pb2 as pb

    p = argparse.ArgumentParser(prog="t")
    add_import_flags(p)
    none = make_spec(**import_values(p.parse_args([])))
    assert none == pb.JobSpec()  # nothing given: the service's defaults, and the same cache key as before
    spec = make_spec(**import_values(p.parse_args(["--subdivision", "cage", "--subdivision-tolerance", "0.01"])))
    assert (spec.subdivision, spec.subdivision_tolerance) == (pb.SUBDIVISION_CAGE, 0.01)
    for bad in (["--subdivision", "smooth"], ["--subdivision-tolerance", "0.5"], ["--subdivision-tolerance", "0"]):
        with pytest.raises(SystemExit):
            p.parse_args(bad)
    assert "must be in [1e-06, 0.1]" in capsys.readouterr().err
