"""The bundle manifest schema (nbvh.v1.BundleManifest), generated from proto/nbvh/v1/manifest.proto."""

try:
    from nbvh.proto.nbvh.v1.manifest_pb2 import (  # noqa: F401
        Accuracy,
        Bounds,
        BundleManifest,
        HashGridConfig,
        LodCut,
        MlpConfig,
        ModelConfig,
        OutputHead,
        Quality,
        SourceAsset,
        TrainingStats,
        Vec3,
    )
except ImportError as exc:  # pragma: no cover - only on a tree that was never built
    raise ImportError("nbvh.proto was not generated: run `pip install -e .` or `python setup.py protos`") from exc

MANIFEST_SCHEMA = "nbvh.v1.BundleManifest"
