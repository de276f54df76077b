"""nbvh.worker: the engine. ``intake`` (safe upload unpacking, below everything else), ``assets`` (import),
``oracle`` (Embree ground truth), ``bvh`` (the full SAH BVH), ``engine`` (tree cut, model, training, export),
``fidelity`` (renders and metrics against decimation), ``jobs`` (one service job in a process of its own);
``settings`` reads settings dataclasses from fields, ``cli`` is ``nbvh-worker``."""
