"""Container health check for nbvh-server: asks the standard grpc.health.v1 service on the gRPC port.

Docker and compose run it (HEALTHCHECK, compose `healthcheck`); Kubernetes does not need it, its kubelet speaks
gRPC health natively (`grpc:` probes). It exits 0 when the server answers SERVING, 1 otherwise, and uses only
packages the server itself depends on (grpcio, grpcio-health-checking), so the image needs no extra binary.

    python grpc_health_check.py [ADDRESS] [--service NAME] [--timeout S] [--tls-server-name NAME]

With NBVH_SERVER_TLS_CERT set (the server then serves TLS only) it connects over TLS, trusting that certificate;
--tls-server-name is the name the certificate was issued for (default: localhost).
"""

from __future__ import annotations

import argparse
import os
import sys

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("address", nargs="?", default="127.0.0.1:50051")
    parser.add_argument("--service", default="", help="health service name ('' = the whole server)")
    parser.add_argument("--timeout", type=float, default=3.0)
    parser.add_argument("--tls-server-name", default="localhost")
    args = parser.parse_args(argv)

    cert = os.environ.get("NBVH_SERVER_TLS_CERT", "")
    if cert:
        with open(cert, "rb") as f:
            credentials = grpc.ssl_channel_credentials(root_certificates=f.read())
        channel = grpc.secure_channel(
            args.address, credentials, options=[("grpc.ssl_target_name_override", args.tls_server_name)]
        )
    else:
        channel = grpc.insecure_channel(args.address)
    try:
        with channel:
            reply = health_pb2_grpc.HealthStub(channel).Check(
                health_pb2.HealthCheckRequest(service=args.service), timeout=args.timeout
            )
    except grpc.RpcError as exc:
        print(f"unhealthy: {exc.code().name}: {exc.details()}", file=sys.stderr)
        return 1
    status = health_pb2.HealthCheckResponse.ServingStatus.Name(reply.status)
    if reply.status != health_pb2.HealthCheckResponse.SERVING:
        print(f"unhealthy: {status}", file=sys.stderr)
        return 1
    print(status)
    return 0


if __name__ == "__main__":
    sys.exit(main())
