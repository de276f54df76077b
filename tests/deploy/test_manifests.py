"""deploy/: the facts the service relies on, read from the compose file, the Kubernetes manifests and the
Dockerfiles, plus the schema validation of scripts/validate_deploy.sh (the slow test at the end).

No container engine or cluster is needed: the commands are parsed by the real nbvh CLIs, the environment
variable names are checked against ServerConfig and WorkerSettings, selectors against pod labels.
"""

from __future__ import annotations

import dataclasses
import json
import re
import shutil
import subprocess
from pathlib import Path

import pytest

yaml = pytest.importorskip("yaml")

ROOT = Path(__file__).resolve().parents[2]
DEPLOY = ROOT / "deploy"
K8S = DEPLOY / "k8s"
QUEUES = {"gpu", "cpu"}
# Credentials only the server holds: workers get presigned URLs and talk to Redis only.
SERVER_ONLY = {"NBVH_SERVER_DATABASE_URL", "AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY"}
# Names the deployment contract fixes (the distributed mode reads them), on top of ServerConfig's fields.
CONTRACT_SERVER_ENV = {
    "NBVH_SERVER_DATA_DIR",
    "NBVH_SERVER_DATABASE_URL",
    "NBVH_SERVER_BLOB_URL",
    "NBVH_SERVER_S3_ENDPOINT_URL",
    "NBVH_SERVER_BROKER_URL",
    "NBVH_SERVER_REQUIRE_AUTH",
    "NBVH_SERVER_TLS_CERT",
    "NBVH_SERVER_TLS_KEY",
}
AWS_ENV = {"AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY", "AWS_DEFAULT_REGION"}
CONTRACT_WORKER_ENV = {"NBVH_WORKER_BROKER_URL", "NBVH_WORKER_THREADS", "NBVH_WORKER_SCRATCH_DIR"}


# ---- loading ------------------------------------------------------------------------------------------------------
def _docs(path: Path) -> list[dict]:
    return [d for d in yaml.safe_load_all(path.read_text()) if d]


def _manifest_files() -> list[Path]:
    return sorted(p for p in K8S.rglob("*.yaml") if p.name != "kustomization.yaml")


@pytest.fixture(scope="module")
def k8s() -> list[dict]:
    objects = []
    for path in _manifest_files():
        for doc in _docs(path):
            doc.setdefault("metadata", {}).setdefault("namespace", "nbvh")  # kustomization.yaml sets it
            objects.append(doc)
    return objects


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load((DEPLOY / "compose.yaml").read_text())  # SafeLoader resolves the `<<` merges


def _kind(objects, kind):
    return [o for o in objects if o["kind"] == kind]


def _named(objects, kind, name):
    found = [o for o in objects if o["kind"] == kind and o["metadata"]["name"] == name]
    assert len(found) == 1, f"expected one {kind} {name}, found {len(found)}"
    return found[0]


def _pod_spec(obj):
    return (
        obj["spec"]["jobTemplate"]["spec"]["template"]["spec"]
        if obj["kind"] == "CronJob"
        else obj["spec"]["template"]["spec"]
    )


def _workloads(objects):
    return [o for o in objects if o["kind"] in ("Deployment", "Job", "StatefulSet", "DaemonSet")]


def _containers(objects):
    for obj in _workloads(objects):
        for c in _pod_spec(obj)["containers"]:
            yield obj, c


def _nbvh_command(container) -> list[str]:
    """What runs: `command` replaces the image's entrypoint (tini), `args` its CMD; nbvh uses args."""
    return [str(a) for a in container.get("command", []) + container.get("args", [])]


def _dockerfile_cmds(path: Path) -> dict[str, list[str]]:
    """{stage name: CMD} of a Dockerfile's stages that have a CMD."""
    cmds, stage = {}, None
    for line in path.read_text().splitlines():
        m = re.match(r"FROM\s+\S+(?:\s+AS\s+(\S+))?", line, re.I)
        if m:
            stage = m.group(1)
        m = re.match(r"CMD\s+(\[.*\])\s*$", line)
        if m:
            cmds[stage] = json.loads(m.group(1))
    return cmds


# ---- kustomization --------------------------------------------------------------------------------------------
def test_kustomization_lists_every_manifest():
    for folder in (K8S, K8S / "jobs"):
        listed = set(yaml.safe_load((folder / "kustomization.yaml").read_text())["resources"])
        present = {p.name for p in folder.glob("*.yaml") if p.name != "kustomization.yaml"}
        assert listed == present, f"{folder}: listed {sorted(listed)} but has {sorted(present)}"


# ---- the commands --------------------------------------------------------------------------------------------
def test_every_nbvh_command_is_a_valid_cli_call(k8s, compose):
    """Each nbvh container runs `nbvh-server serve` / `nbvh-worker serve` (or a token one-shot), and the real
    CLI parsers accept the arguments exactly as written."""
    from nbvh.server.cli import build_parser as server_parser
    from nbvh.worker.cli import build_parser as worker_parser

    parsers = {"nbvh-server": server_parser(), "nbvh-worker": worker_parser()}
    commands = []
    for obj, c in _containers(k8s):
        if "nbvh-server" in c["image"] or "nbvh-worker" in c["image"]:
            commands.append((f"{obj['kind']} {obj['metadata']['name']}", c["image"], _nbvh_command(c)))
    for name, service in compose["services"].items():
        if service["image"].startswith(("nbvh-server", "nbvh-worker")):
            commands.append((f"compose {name}", service["image"], [str(a) for a in service["command"]]))
    for dockerfile in ("server", "worker"):
        for stage, cmd in _dockerfile_cmds(DEPLOY / "docker" / f"{dockerfile}.Dockerfile").items():
            commands.append((f"{dockerfile}.Dockerfile {stage}", f"nbvh-{dockerfile}", cmd))
    assert len(commands) >= 10
    for where, image, cmd in commands:
        program = "nbvh-server" if "nbvh-server" in image else "nbvh-worker"
        assert cmd[0] == program, f"{where}: runs {cmd[0]!r} in the {program} image"
        if cmd[1:3] == ["token", "create"]:
            assert "Job" in where or "compose" in where, where
        else:
            assert cmd[1] == "serve", f"{where}: {cmd}"
        try:
            parsers[program].parse_args(cmd[1:])
        except SystemExit:
            pytest.fail(f"{where}: {program} rejects {cmd[1:]} (its argparse error is above)")


def test_server_listens_on_the_contract_ports(k8s, compose):
    expected = ["serve", "--host", "0.0.0.0", "--grpc-port", "50051", "--http-port", "8080"]
    deployment = _named(k8s, "Deployment", "nbvh-server")
    (container,) = _pod_spec(deployment)["containers"]
    assert _nbvh_command(container)[1:] == expected
    assert {p["containerPort"] for p in container["ports"]} == {50051, 8080}
    service = _named(k8s, "Service", "nbvh-server")
    assert {p["port"] for p in service["spec"]["ports"]} == {50051, 8080}
    assert compose["services"]["server"]["command"][1:] == expected
    assert _dockerfile_cmds(DEPLOY / "docker" / "server.Dockerfile")["runtime"][1:] == expected


def test_worker_queues_match_their_deployment_image_target_and_trigger(k8s, compose):
    for queue in QUEUES:
        deployment = _named(k8s, "Deployment", f"nbvh-worker-{queue}")
        (container,) = _pod_spec(deployment)["containers"]
        assert _nbvh_command(container) == ["nbvh-worker", "serve", "--queues", queue]
        assert container["image"].endswith(f"-{queue}"), container["image"]
        assert compose["services"][f"worker-{queue}"]["command"] == ["nbvh-worker", "serve", "--queues", queue]
        assert compose["services"][f"worker-{queue}"]["build"]["target"] == queue
    cmds = _dockerfile_cmds(DEPLOY / "docker" / "worker.Dockerfile")
    assert {stage: cmd[-1] for stage, cmd in cmds.items()} == {"cpu": "cpu", "gpu": "gpu"}


# ---- GPU, probes, disruption budgets, autoscaling -------------------------------------------------------------
def test_gpu_worker_requests_a_gpu_and_cpu_worker_none(k8s, compose):
    gpu = _pod_spec(_named(k8s, "Deployment", "nbvh-worker-gpu"))
    (container,) = gpu["containers"]
    limits, requests = container["resources"]["limits"], container["resources"].get("requests", {})
    assert int(limits["nvidia.com/gpu"]) >= 1
    # Extended resources cannot be overcommitted: a request, where given, must equal the limit.
    assert requests.get("nvidia.com/gpu", limits["nvidia.com/gpu"]) == limits["nvidia.com/gpu"]
    assert any(t["key"] == "nvidia.com/gpu" for t in gpu["tolerations"])
    assert gpu["nodeSelector"]
    cpu = _pod_spec(_named(k8s, "Deployment", "nbvh-worker-cpu"))
    assert "nvidia.com/gpu" not in json.dumps(cpu)
    devices = compose["services"]["worker-gpu"]["deploy"]["resources"]["reservations"]["devices"]
    assert devices[0]["driver"] == "nvidia" and "gpu" in devices[0]["capabilities"]
    assert compose["services"]["worker-gpu"]["profiles"] == ["gpu"]


def test_server_has_grpc_health_probes_on_50051(k8s):
    (container,) = _pod_spec(_named(k8s, "Deployment", "nbvh-server"))["containers"]
    for probe in ("livenessProbe", "readinessProbe", "startupProbe"):
        assert container[probe]["grpc"]["port"] == 50051, probe
    assert container["readinessProbe"]["grpc"]["service"] == "nbvh.v1.CompressionService"


def test_every_deployment_has_a_disruption_budget_selecting_it_alone(k8s):
    deployments = _kind(k8s, "Deployment")
    budgets = _kind(k8s, "PodDisruptionBudget")
    assert {d["metadata"]["name"] for d in deployments} == {"nbvh-server", "nbvh-worker-gpu", "nbvh-worker-cpu"}

    def selects(pdb, deployment):
        wanted = pdb["spec"]["selector"]["matchLabels"].items()
        labels = deployment["spec"]["template"]["metadata"]["labels"]
        return pdb["metadata"]["namespace"] == deployment["metadata"]["namespace"] and all(
            labels.get(k) == v for k, v in wanted
        )

    for deployment in deployments:
        matching = [p for p in budgets if selects(p, deployment)]
        assert len(matching) == 1, f"{deployment['metadata']['name']}: {len(matching)} budgets select it"
        others = [d["metadata"]["name"] for d in deployments if d is not deployment and selects(matching[0], d)]
        assert not others, f"budget {matching[0]['metadata']['name']} also selects {others}"
        # The Deployment's own selector must be part of its pod labels too (the API server checks this).
        labels = deployment["spec"]["template"]["metadata"]["labels"]
        assert deployment["spec"]["selector"]["matchLabels"].items() <= labels.items()


def test_keda_scales_each_worker_on_its_queue(k8s):
    scaled = _kind(k8s, "ScaledObject")
    seen = set()
    for so in scaled:
        target = so["spec"]["scaleTargetRef"]["name"]
        deployment = _named(k8s, "Deployment", target)
        queue = _nbvh_command(_pod_spec(deployment)["containers"][0])[-1]
        (trigger,) = so["spec"]["triggers"]
        assert trigger["type"] == "redis"
        assert trigger["metadata"]["listName"] == queue, f"{so['metadata']['name']} watches the wrong list"
        assert trigger["metadata"]["listLength"] == "1"  # one job per worker process
        auth = _named(k8s, "TriggerAuthentication", trigger["authenticationRef"]["name"])
        for ref in auth["spec"]["secretTargetRef"]:
            secret = _named(k8s, "Secret", ref["name"])
            assert ref["key"] in secret["stringData"], ref
        assert "replicas" not in deployment["spec"], f"{target}: a fixed replica count fights KEDA"
        seen.add(queue)
    assert seen == QUEUES


def test_workers_finish_their_job_before_stopping(k8s, compose):
    for queue in QUEUES:
        spec = _pod_spec(_named(k8s, "Deployment", f"nbvh-worker-{queue}"))
        assert spec["terminationGracePeriodSeconds"] >= 3600
        assert compose["services"][f"worker-{queue}"]["stop_grace_period"] == "1h"


# ---- environment and secrets ----------------------------------------------------------------------------------
def _allowed_env() -> tuple[set[str], set[str]]:
    from nbvh.server.config import ServerConfig

    server = {f"NBVH_SERVER_{f.name.upper()}" for f in dataclasses.fields(ServerConfig) if f.name != "extra"}
    worker = set(CONTRACT_WORKER_ENV)
    try:
        from nbvh.worker.jobs.worker_settings import WorkerSettings

        worker |= {f"NBVH_WORKER_{f.name.upper()}" for f in dataclasses.fields(WorkerSettings)}
    except ImportError:  # the distributed worker not installed: the contract's names only
        pass
    return server | CONTRACT_SERVER_ENV | AWS_ENV, worker


def _k8s_env(objects, container) -> set[str]:
    names = {e["name"] for e in container.get("env", [])}
    for source in container.get("envFrom", []):
        if "configMapRef" in source:
            names |= set(_named(objects, "ConfigMap", source["configMapRef"]["name"])["data"])
        if "secretRef" in source:
            names |= set(_named(objects, "Secret", source["secretRef"]["name"])["stringData"])
    return names


def test_env_names_are_settings_the_programs_read(k8s, compose):
    server_env, worker_env = _allowed_env()
    checked = 0
    for obj, c in _containers(k8s):
        names = _k8s_env(k8s, c)
        if "nbvh-server" in c["image"]:
            assert names <= server_env, f"{obj['metadata']['name']}: unknown {sorted(names - server_env)}"
        elif "nbvh-worker" in c["image"]:
            assert names <= worker_env, f"{obj['metadata']['name']}: unknown {sorted(names - worker_env)}"
            assert not names & SERVER_ONLY, f"{obj['metadata']['name']} gets server credentials"
        checked += 1
    for name, service in compose["services"].items():
        names = set(service.get("environment", {}))
        if service["image"].startswith("nbvh-server"):
            assert names <= server_env, f"compose {name}: unknown {sorted(names - server_env)}"
        elif service["image"].startswith("nbvh-worker"):
            assert names <= worker_env, f"compose {name}: unknown {sorted(names - worker_env)}"
            assert not names & SERVER_ONLY, f"compose {name} gets server credentials"
        checked += 1
    assert checked >= 10
    # The server reaches everything the distributed mode needs.
    (server,) = _pod_spec(_named(k8s, "Deployment", "nbvh-server"))["containers"]
    assert {
        "NBVH_SERVER_DATABASE_URL",
        "NBVH_SERVER_BLOB_URL",
        "NBVH_SERVER_BROKER_URL",
        "NBVH_SERVER_REQUIRE_AUTH",
        "AWS_ACCESS_KEY_ID",
        "AWS_SECRET_ACCESS_KEY",
    } <= _k8s_env(k8s, server)
    assert {
        "NBVH_SERVER_DATABASE_URL",
        "NBVH_SERVER_BLOB_URL",
        "NBVH_SERVER_S3_ENDPOINT_URL",
        "NBVH_SERVER_BROKER_URL",
        "NBVH_SERVER_REQUIRE_AUTH",
    } <= set(compose["services"]["server"]["environment"])
    assert compose["services"]["server"]["environment"]["NBVH_SERVER_REQUIRE_AUTH"] == "true"


def test_secret_and_configmap_references_resolve(k8s):
    for obj, c in _containers(k8s):
        for e in c.get("env", []):
            ref = e.get("valueFrom", {}).get("secretKeyRef")
            if ref:
                assert ref["key"] in _named(k8s, "Secret", ref["name"])["stringData"], (obj["metadata"]["name"], ref)


def test_secret_templates_hold_placeholders_only(k8s):
    """No credential is ever committed: every secret value is marked for replacement."""
    not_secret = {"redis-address"}  # where KEDA finds Redis: an address, kept beside its password
    for secret in _kind(k8s, "Secret"):
        for key, value in secret["stringData"].items():
            if key not in not_secret:
                assert "REPLACE_ME" in value, f"{secret['metadata']['name']}/{key} is not a placeholder"
    assert (K8S / "secrets.yaml").read_text().startswith("# TEMPLATE")


def test_pods_run_unprivileged(k8s):
    for obj in _workloads(k8s):
        spec = _pod_spec(obj)
        assert spec["securityContext"]["runAsNonRoot"] is True, obj["metadata"]["name"]
        assert spec["automountServiceAccountToken"] is False, obj["metadata"]["name"]
        for c in spec["containers"]:
            sc = c["securityContext"]
            assert sc["allowPrivilegeEscalation"] is False and sc["readOnlyRootFilesystem"] is True
            assert sc["capabilities"]["drop"] == ["ALL"]


# ---- the real validators -------------------------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_validate_deploy_script_passes():
    """hadolint, the build context, check-jsonschema (compose-spec, KEDA), compose-go, kustomize and
    kubernetes-validate, as CI runs them (scripts/validate_deploy.sh)."""
    if shutil.which("bash") is None:
        pytest.skip("bash not found")
    result = subprocess.run(
        ["bash", str(ROOT / "scripts" / "validate_deploy.sh")], cwd=ROOT, capture_output=True, text=True, timeout=1700
    )
    assert result.returncode == 0, result.stdout[-6000:] + result.stderr[-3000:]
    assert "deploy validation passed" in result.stdout
