"""Fidelity evaluation: how closely renders of an nbvh bundle match renders of the original asset.

* :mod:`~nbvh.worker.fidelity.render` -- cameras (frame-filling or orbit) and the renders of a bundle, a mesh or
  a hybrid scene from the same rays.
* :mod:`~nbvh.worker.fidelity.metrics` -- per-view image metrics (LDR-FLIP on the shaded image, hit mismatch,
  depth / normal / albedo errors) and their aggregation over views.
* :mod:`~nbvh.worker.fidelity.baselines` -- the decimated mesh at equal runtime bytes, and Draco on disk.
* :mod:`~nbvh.worker.fidelity.report` -- ``nbvh-worker eval``: renders, EXRs, error maps and ``metrics.json``.
* :mod:`~nbvh.worker.fidelity.validation` -- the quick renders behind ``--target-flip`` and the manifest's quality.
* :mod:`~nbvh.worker.fidelity.preview` -- the reference | neural | error preview image of a job.
* :mod:`~nbvh.worker.fidelity.hybrid` -- scenes that mix bundles and triangle assets.
* :mod:`~nbvh.worker.fidelity.exr_io` -- multi-channel float OpenEXR read / write for the per-view channel dumps.

Submodules are imported explicitly (``from nbvh.worker.fidelity.metrics import ...``); this package file imports
nothing so that importing one submodule never pulls in the heavier ones.
"""
