"""The API's protos under buf (buf.yaml): lint, breaking changes against the released API, documented errors."""

from __future__ import annotations

import ast
import re
import shutil
import subprocess
from pathlib import Path

import pytest
from google.protobuf import descriptor_pb2

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "scripts" / "check_proto.sh"
BASELINE = ROOT / "proto" / "api-baseline.binpb"
SERVICE_PROTO = ROOT / "proto" / "nbvh" / "v1" / "service.proto"
FILES = [f"nbvh/proto/nbvh/v1/{name}.proto" for name in ("manifest", "options", "service", "worker")]


def _run(*args: str | Path, cwd: Path = ROOT) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(a) for a in args], cwd=cwd, capture_output=True, text=True, timeout=900)


@pytest.fixture(scope="module")
def buf() -> Path:
    """The pinned buf, built from its Go module into build/tools on the first run (minutes, once)."""
    run = _run(SCRIPT, "--print-buf")
    if run.returncode != 0 and "needs buf" in run.stderr:
        pytest.skip(run.stderr.strip())
    assert run.returncode == 0, run.stdout + run.stderr
    return Path(run.stdout.strip().splitlines()[-1])


@pytest.mark.slow
def test_the_protos_pass_buf_lint_and_buf_breaking_against_the_released_api(buf):
    run = _run(SCRIPT)
    assert run.returncode == 0, run.stdout + run.stderr
    count = len(list((ROOT / "proto" / "nbvh" / "v1").glob("*.proto")))  # every API proto, however many
    assert f"{count} proto files pass buf lint and buf breaking" in run.stdout


@pytest.mark.slow
def test_buf_breaking_catches_a_renamed_field_and_enum_value(buf, tmp_path):
    # A copy of the module with two published names changed: the baseline must hold the API, not be vacuous.
    shutil.copy(ROOT / "buf.yaml", tmp_path / "buf.yaml")
    target = tmp_path / "proto-root" / "nbvh" / "proto" / "nbvh" / "v1"
    target.mkdir(parents=True)
    for proto in (ROOT / "proto" / "nbvh" / "v1").glob("*.proto"):
        shutil.copy(proto, target)
    service = target / "service.proto"
    text = service.read_text()
    changed = text.replace("uint64 after_sequence = 2;", "uint64 after_seq = 2;").replace(
        "  QUEUED = 1;", "  JOB_STATE_QUEUED = 1;"
    )
    assert changed.count("\n") == text.count("\n") and changed != text
    service.write_text(changed)
    run = _run(buf, "breaking", "--against", BASELINE, cwd=tmp_path)
    assert run.returncode != 0
    assert 'changed name from "after_sequence" to "after_seq"' in run.stdout, run.stdout + run.stderr
    assert 'changed name from "QUEUED" to "JOB_STATE_QUEUED"' in run.stdout


def test_the_baseline_is_the_whole_api_under_its_protoc_names():
    image = descriptor_pb2.FileDescriptorSet.FromString(BASELINE.read_bytes())
    by_name = {f.name: f for f in image.file}
    assert set(FILES) <= set(by_name), sorted(by_name)
    service = by_name["nbvh/proto/nbvh/v1/service.proto"]
    assert [s.name for s in service.service] == ["CompressionService"]
    assert "CreateJob" in {m.name for m in service.service[0].method}


def _raised_reasons(path: Path) -> set[str]:
    """The ErrorInfo reasons a server module raises: ServiceError(status, message, REASON, ...) and
    invalid(message, REASON, ...) with a literal reason."""
    reasons = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name):
            position = {"ServiceError": 2, "invalid": 1}.get(node.func.id)
            if position is not None and len(node.args) > position:
                reason = node.args[position]
                if isinstance(reason, ast.Constant) and isinstance(reason.value, str):
                    reasons.add(reason.value)
                elif isinstance(reason, ast.JoinedStr):  # f"ASSET_{code}": the intake's codes, as ASSET_<CODE>
                    reasons.add("ASSET_<CODE>")
                else:  # invalid() itself, passing its argument on
                    assert isinstance(reason, ast.Name), ast.dump(reason)
    return reasons


def test_service_proto_documents_every_error_reason_the_grpc_service_returns():
    modules = ("core.py", "grpc_api.py", "rate_limit.py", "webhook_api.py")
    raised = set().union(*(_raised_reasons(ROOT / "server" / f) for f in modules))
    assert {"JOB_NOT_FOUND", "MISSING_HEADER", "ASSET_<CODE>"} <= raised  # the scan finds them
    comments = "\n".join(re.findall(r"//(.*)", SERVICE_PROTO.read_text()))
    documented = set(re.findall(r"\b[A-Z][A-Z0-9_]*(?:<CODE>)?", comments))
    assert raised - documented == set(), "reasons raised but not documented in service.proto's RPC comments"
