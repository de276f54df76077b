"""The job spec's scene mode in words ("flatten", "per-prototype"): what the client's flags, the server's
validation and the job process share. Stdlib and the generated contract only."""

from __future__ import annotations

from nbvh.proto.enum_words import word_of
from nbvh.proto.nbvh.v1 import service_pb2 as pb

MODES = {"flatten": pb.SCENE_MODE_FLATTEN, "per-prototype": pb.SCENE_MODE_PER_PROTOTYPE}
"""The words of the SceneMode enum; UNSPECIFIED reads as "flatten" (a v1 client that does not ask gets a bundle)."""
PACKAGE_SUFFIX = ".scene.zip"
"""How a scene package's download is named (``JOB.scene.zip``; a bundle is ``JOB.nbvh``)."""


def mode_word(value: int) -> str:
    """ "flatten" or "per-prototype" for a SceneMode value (UNSPECIFIED: "flatten"); ValueError for an unknown one."""
    return word_of(value, MODES, "flatten", "scene mode")


def result_filename(job_id: str, bundle: pb.BundleInfo) -> str:
    """The name a job's result downloads as: a bundle or a scene package."""
    return f"{job_id}{PACKAGE_SUFFIX}" if bundle.scene_package else f"{job_id}.nbvh"
