"""Fidelity evaluation: how closely renders of an nbvh bundle match renders of the original asset.

* :mod:`nbvh.worker.fidelity.metrics` -- per-view image metrics (LDR-FLIP on the shaded image, hit mismatch,
  depth / normal / albedo errors) and their aggregation over views.
* :mod:`nbvh.worker.fidelity.exr_io` -- multi-channel float OpenEXR read / write for the per-view channel dumps.

Submodules are imported explicitly (``from nbvh.worker.fidelity.metrics import ...``); this package file imports
nothing so that importing one submodule never pulls in the heavier ones.
"""
