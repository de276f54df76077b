"""nbvh.worker.scene: scene jobs, an asset whose pieces repeat compressed per prototype into a scene package.

Modules: ``job`` (the mode, the job, the package and its manifest), ``budget`` (bundle or triangles by bytes, the
split of one ``--max-bytes`` across prototypes), ``mesh_file`` (kept prototypes as GLB). docs/engine.md, "Scenes".
"""
