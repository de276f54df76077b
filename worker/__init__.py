"""nbvh.worker: the engine. Asset import, Embree oracle, BVH, model, training, export."""
