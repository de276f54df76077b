"""The OpenAPI document without a network: its schemas come from the proto descriptors, its problem schema
names every code the server can raise, and every operation documents its bodies, statuses and security."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from nbvh.proto.nbvh.v1 import service_pb2 as pb
from nbvh.server.openapi_errors import ERROR_CODES, HTTP_STATUS
from nbvh.server.openapi_schema import message_schemas, proto_comments
from tests.support.processes import REPO
from tests.support.service import fast_config

RAISERS = {"ServiceError": 2, "invalid": 1, "problem": 3}
"""Callables that take a reason code, and the position of that argument."""


def raised_codes() -> dict[str, int | None]:
    """Every literal reason code in server/, with the HTTP status its call implies (None: not known here)."""
    found: dict[str, int | None] = {}
    for path in (REPO / "server").rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if not isinstance(node, ast.Call):
                continue
            name = getattr(node.func, "id", getattr(node.func, "attr", ""))
            where = RAISERS.get(name)
            if where is None or len(node.args) <= where or not isinstance(node.args[where], ast.Constant):
                continue
            status = None
            first = node.args[0]
            if name == "invalid":
                status = 400
            elif isinstance(first, ast.Constant):
                status = HTTP_STATUS.get(first.value) if name == "ServiceError" else first.value
            found[node.args[where].value] = status
    return found


def test_every_raised_code_is_in_the_catalogue_with_its_status():
    codes = raised_codes()
    assert len(codes) > 20  # the scan found the calls
    for code, status in codes.items():
        assert code in ERROR_CODES, f"{code} is raised but not in openapi_errors.ERROR_CODES"
        if status is not None:
            assert ERROR_CODES[code][0] == status, code
    assert {"ASSET_TRUNCATED", "ASSET_UNSAFE_ARCHIVE", "ASSET_EMPTY"} <= set(ERROR_CODES)
    assert codes["TOO_MANY_REQUESTS"] == codes["TOO_MANY_SUBMISSIONS"] == 429  # the rate limits' refusals


def test_message_schemas_follow_the_proto3_json_mapping():
    schemas = message_schemas(pb.Job.DESCRIPTOR, pb.JobEvent.DESCRIPTOR, pb.ListJobsResponse.DESCRIPTOR)
    job = schemas["Job"]["properties"]
    assert job["asset_size"]["type"] == "string" and job["asset_size"]["pattern"] == "^[0-9]+$"  # uint64
    assert job["create_time"] == {"type": "string", "format": "date-time"}
    assert job["state"] == {"allOf": [{"$ref": "#/components/schemas/JobState"}]}
    assert schemas["JobState"]["enum"][1:] == ["QUEUED", "RUNNING", "SUCCEEDED", "FAILED", "CANCELLED"]
    assert job["report_files"]["type"] == "array"
    assert job["name"]["description"] == '"jobs/{id}"'  # a trailing comment in service.proto
    spec = schemas["JobSpec"]["properties"]
    assert spec["labels"] == {
        "type": "object",
        "additionalProperties": {"type": "string"},
        "description": 'filterable in ListJobs ("label.key=value")',
    }
    assert spec["lods"]["minimum"] == 1 and spec["lods"]["maximum"] == 7  # the knob annotation
    assert spec["preset"]["enum"] == ["tiny", "fast", "balanced", "paper"]
    assert schemas["TrainingProgress"]["properties"]["losses"]["additionalProperties"] == {"type": "number"}
    assert set(schemas) >= {"JobSpec", "JobEvent", "EventType", "BundleInfo", "JobError", "ListJobsResponse"}


def test_comment_parser_reads_leading_and_trailing_comments(tmp_path):
    proto = tmp_path / "x.proto"
    proto.write_text(
        "// A thing.\nmessage Thing {\n  // Its size,\n  // in bytes.\n  uint64 size = 1;\n"
        '  string name = 2 [(knob) = {\n    doc: "x"\n  }];  // ignored: inside options\n'
        "  bool on = 3;  // switched on\n}\nenum Mode {\n  MODE_A = 0;  // first\n}\n"
    )
    assert proto_comments(proto) == {
        "Thing": "A thing.",
        "Thing.size": "Its size, in bytes.",
        "Thing.on": "switched on",
        "Mode.MODE_A": "first",
    }


@pytest.fixture
def document(tmp_path) -> dict:
    from nbvh.server.auth import Authenticator
    from nbvh.server.core import ServiceCore
    from nbvh.server.rest_api import build_rest_app

    core = ServiceCore(fast_config(tmp_path / "data"))
    try:
        yield build_rest_app(core, Authenticator(core.store)).openapi()
    finally:
        core.store.close()


def test_document_operations(document):
    paths = document["paths"]
    assert document["security"] == [{"bearerAuth": []}]
    assert document["components"]["securitySchemes"]["bearerAuth"]["scheme"] == "bearer"
    problem = document["components"]["schemas"]["Problem"]
    assert problem["properties"]["code"]["enum"] == list(ERROR_CODES)
    create = paths["/v1/jobs"]["post"]
    assert set(create["requestBody"]["content"]) == {"application/octet-stream", "multipart/form-data"}
    form = create["requestBody"]["content"]["multipart/form-data"]["schema"]
    assert set(form["properties"]) == {"file", "spec", "root_file"} and form["required"] == ["file"]
    assert {p["name"] for p in create["parameters"]} == {"filename", "root_file", "spec", "sha256", "Idempotency-Key"}
    assert set(create["responses"]) == {"201", "400", "401", "409", "429", "500", "503"}
    assert "GetJob" in create["responses"]["201"]["links"]
    events = paths["/v1/jobs/{job_id}/events"]["get"]["responses"]["200"]["content"]
    assert list(events) == ["text/event-stream"]
    bundle = paths["/v1/jobs/{job_id}/bundle"]["get"]["responses"]
    assert list(bundle["206"]["content"]) == ["application/octet-stream"]
    assert {"ETag", "Accept-Ranges", "Content-Range"} <= set(bundle["206"]["headers"])
    assert "416" in bundle
    hook = paths["/v1/webhooks"]["post"]
    body = hook["requestBody"]["content"]["application/json"]["schema"]
    assert body == {"$ref": "#/components/schemas/CreateWebhookRequest"} and set(hook["responses"]) >= {"201", "400"}
    request = document["components"]["schemas"]["CreateWebhookRequest"]["properties"]
    assert request["url"]["pattern"] == "^https?://" and "job.succeeded" in request["events"]["items"]["enum"]
    assert "404" in paths["/v1/webhooks/{webhook_id}/deliveries"]["get"]["responses"]
    for path, methods in paths.items():
        for method, op in methods.items():
            assert "401" in op["responses"] and "500" in op["responses"], (method, path)
            limited = op["responses"]["429"]  # every call counts against the tenant's rate limit
            assert limited["headers"]["Retry-After"]["schema"] == {"type": "integer", "minimum": 1}, (method, path)
            assert all(r["content"] for s, r in op["responses"].items() if s >= "400"), (method, path)
            for param in op["parameters"]:
                if param["in"] == "path":
                    assert param["schema"]["pattern"].startswith("^"), (method, path, param)
    assert Path(REPO / "proto/nbvh/v1/service.proto").exists()
