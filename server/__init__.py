"""nbvh.server: the compression service (gRPC + REST). Built on nbvh.worker; see issue 5."""
