"""nbvh.proto: the contracts, versioned as nbvh.v1: the bundle manifest schema (``manifest``), the service API
(``service.proto``, its job knobs annotated with ``options.proto`` and read by ``job_spec``) and the worker
contract (``worker.proto``, with its Redis names and encodings in ``worker``).

The ``*_pb2`` modules are generated from the ``.proto`` files at build time (``python setup.py protos`` or any
``pip install``); they are never edited by hand.
"""
