"""The API's JobSpec -> the engine's CompressConfig (the spec's preset, then every knob it sets on top; the knobs
and their validation are declared in the contract: nbvh.proto.job_spec) and the importer's ImportOptions."""

from __future__ import annotations

from nbvh.proto import job_spec
from nbvh.proto.nbvh.v1 import service_pb2 as pb
from nbvh.worker.assets.options import ImportOptions
from nbvh.worker.engine.config import CompressConfig, preset


def spec_to_config(spec: pb.JobSpec, threads: int = 0) -> CompressConfig:
    """The configuration a job trains with (raises job_spec.SpecError for a refused spec)."""
    job_spec.validate(spec)
    config = preset(spec.preset or job_spec.DEFAULT_PRESET)
    job_spec.apply(spec, config)
    if threads:
        config.train.threads = threads
    return config


def spec_to_import_options(spec: pb.JobSpec) -> ImportOptions:
    """What the job's import reads: its variant selections and how subdivision surfaces are read (raises
    job_spec.SpecError for a refused spec)."""
    job_spec.validate(spec)
    return ImportOptions.from_spec(spec)
