"""nbvh.client: the SDK. Bundle codec, Python ray-query runtime and the ``nbvh`` command line."""
