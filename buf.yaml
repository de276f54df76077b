# buf (https://buf.build) lint and breaking-change rules for the API in proto/nbvh/v1. Run by
# scripts/check_proto.sh (which installs the pinned buf), from scripts/check.sh and tests/proto/test_buf.py.
version: v2
modules:
  # protoc compiles the protos with -Inbvh/proto=proto (setup.py generate_protos), so every file is named
  # nbvh/proto/nbvh/v1/*.proto: that is how they import each other, the name the descriptor pool and gRPC
  # reflection know them by, and where the Python modules land (nbvh.proto.nbvh.v1). buf has no such virtual
  # path, so proto-root/ is a module root made of one symlink, proto-root/nbvh/proto -> ../../proto, giving buf
  # the same names.
  - path: proto-root
lint:
  use:
    - STANDARD
    # Every service and RPC says what it does and which errors it returns (the ErrorInfo reasons).
    - COMMENT_SERVICE
    - COMMENT_RPC
  except:
    # The package is nbvh.v1 but the files sit in nbvh/proto/nbvh/v1 (see modules above). Moving them would rename
    # the generated Python modules (nbvh.proto.nbvh.v1.service_pb2) and the files' descriptor names.
    - PACKAGE_DIRECTORY_MATCH
    # Resource-oriented methods (Google AIP-131/133): GetJob, CreateJob and CancelJob return the Job itself and
    # the streams their elements (JobEvent, BundleChunk), not a per-RPC XxxResponse wrapper. Wrapping them now
    # would change the wire format and every client. Requests stay one XxxRequest per RPC
    # (RPC_REQUEST_STANDARD_NAME is on).
    - RPC_RESPONSE_STANDARD_NAME
    - RPC_REQUEST_RESPONSE_UNIQUE
  # ENUM_VALUE_PREFIX stays on, but three published enums predate it and are excepted in place with a
  # "buf:lint:ignore ENUM_VALUE_PREFIX" comment: JobState (QUEUED, ...) and EventType (EVENT_QUEUED, ...) in
  # service.proto, StopReason (STOP_CANCEL, ...) in worker.proto. The JobState and EventType names are the proto3
  # JSON of every REST response and event ("state": "QUEUED", "type": "EVENT_DONE") and the ListJobs filter syntax
  # (state=RUNNING); all three are generated constants (pb.QUEUED, pb.STOP_CANCEL) that clients, servers and
  # workers of other versions use. Prefixing them would break those, and buf breaking (ENUM_VALUE_SAME_NAME).
breaking:
  # FILE: wire, JSON and generated-code compatibility (Python imports per file, so moving a type between files
  # breaks too). The baseline is proto/api-baseline.binpb, the last released API (scripts/check_proto.sh).
  use:
    - FILE
