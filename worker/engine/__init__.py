"""nbvh.worker.engine: the N-BVH itself. ``config`` (every option and the presets), ``cut`` (the error-driven
tree cut and its levels of detail), ``sampling`` and ``first_leaf`` (training rays and their segments), ``model``
(hash grid + MLPs), ``quantize``, ``losses``, ``trainer``, ``budget`` (the byte-budget search), ``export_onnx`` and
``export_bundle``, ``evaluate`` (held-out accuracy), ``pipeline`` (the whole job); native kernels in ``native/``."""

import os

# A training step alternates PyTorch's OpenMP regions with the engine's own threads (sampler, hash-grid kernels)
# and Embree's on the same cores. OpenMP's default is to spin after every region, which steals those cores:
# measured on 2 cores, a fast-preset step took 151 ms spinning and 125 ms passive (draw_segments right after a
# torch op: 2x slower while spinning). Only effective before torch first starts its OpenMP pool; an explicit
# setting is kept.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
