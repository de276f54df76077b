"""The API's JobSpec -> the engine's CompressConfig, with the validation the API promises (INVALID_ARGUMENT)."""
from __future__ import annotations

import hashlib

from google.protobuf import json_format

from nbvh.proto.nbvh.v1 import service_pb2 as pb
from nbvh.worker.engine.config import PRESETS, CompressConfig, preset

DEFAULT_PRESET = "fast"
MAX_LABELS = 64
MAX_LABEL_CHARS = 256


class SpecError(ValueError):
    """A JobSpec field is out of range; ``field`` names it (for google.rpc.BadRequest / problem+json)."""

    def __init__(self, field: str, message: str):
        super().__init__(f"spec.{field}: {message}")
        self.field = field
        self.description = message


def validate_spec(spec: pb.JobSpec) -> None:
    if spec.preset and spec.preset not in PRESETS:
        raise SpecError("preset", f"unknown preset {spec.preset!r}; choose one of {', '.join(PRESETS)}")
    if spec.lods and not 1 <= spec.lods <= 7:
        raise SpecError("lods", f"must be in 1..7, got {spec.lods}")
    if spec.table_log2 and not 8 <= spec.table_log2 <= 24:
        raise SpecError("table_log2", f"must be in 8..24, got {spec.table_log2}")
    if spec.nodes and spec.nodes > 1 << 22:
        raise SpecError("nodes", f"at most {1 << 22}, got {spec.nodes}")
    if spec.steps and spec.steps > 1_000_000:
        raise SpecError("steps", f"at most 1000000, got {spec.steps}")
    if spec.max_bytes and spec.max_bytes < 16 << 10:
        raise SpecError("max_bytes", f"at least 16384 bytes (a bundle's fixed overhead), got {spec.max_bytes}")
    if not 0.0 <= spec.target_flip < 1.0:
        raise SpecError("target_flip", f"must be in [0, 1), got {spec.target_flip}")
    if len(spec.labels) > MAX_LABELS:
        raise SpecError("labels", f"at most {MAX_LABELS} labels, got {len(spec.labels)}")
    for key, value in spec.labels.items():
        if not key or len(key) > MAX_LABEL_CHARS or len(value) > MAX_LABEL_CHARS or any(c in key for c in " =\t\n"):
            raise SpecError("labels", f"label {key!r}: keys are 1..{MAX_LABEL_CHARS} characters without spaces "
                                      f"or '=', values at most {MAX_LABEL_CHARS}")
    if len(spec.display_name) > 1024:
        raise SpecError("display_name", "at most 1024 characters")


def spec_to_config(spec: pb.JobSpec, threads: int = 0) -> CompressConfig:
    """The configuration a job trains with: the preset, then every non-zero field of the spec on top."""
    validate_spec(spec)
    config = preset(spec.preset or DEFAULT_PRESET)
    if spec.nodes:
        config.cut.target_nodes = spec.nodes
    if spec.lods:
        config.cut.lods = spec.lods
    if spec.table_log2:
        config.model.grid.log2_table_size = spec.table_log2
    if spec.steps:
        config.train.steps = spec.steps
    if spec.seed:
        config.train.seed = spec.seed
    if spec.max_bytes:
        config.targets.max_bytes = spec.max_bytes
    if spec.target_flip:
        config.targets.target_flip = spec.target_flip
    config.train.device = {pb.DEVICE_CPU: "cpu", pb.DEVICE_GPU: "cuda"}.get(spec.device, "auto")
    if threads:
        config.train.threads = threads
    return config


def spec_key(spec: pb.JobSpec) -> str:
    """Identity of what a spec builds: equal for specs that train the same bundle (name and labels excluded)."""
    trained = pb.JobSpec()
    trained.CopyFrom(spec)
    trained.display_name = ""
    trained.labels.clear()
    if not trained.preset:
        trained.preset = DEFAULT_PRESET
    canonical = json_format.MessageToJson(trained, sort_keys=True, indent=0)
    return hashlib.sha256(canonical.encode()).hexdigest()
