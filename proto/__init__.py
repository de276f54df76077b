"""nbvh.proto: the contracts (bundle manifest schema, later the gRPC API), versioned as nbvh.v1.

The ``*_pb2`` modules are generated from the ``.proto`` files at build time (``python setup.py protos`` or any
``pip install``); they are never edited by hand.
"""
