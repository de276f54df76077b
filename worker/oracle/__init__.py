"""nbvh.worker.oracle: ground-truth ray queries (closest hit, occlusion, shading) on the original triangles.

Training data for N-BVH models comes from here: :class:`EmbreeOracle` traces rays through Embree (``embreex``)
and shades the hits (interpolated normals, albedo = base colour x bilinear texture x vertex colour).
"""

from nbvh.worker.oracle.embree_oracle import DEFAULT_CHUNK, EmbreeOracle, RayHits
from nbvh.worker.oracle.texture_sampling import WRAP_MODES, sample_bilinear

__all__ = ["DEFAULT_CHUNK", "WRAP_MODES", "EmbreeOracle", "RayHits", "sample_bilinear"]
