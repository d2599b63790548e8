"""The Kubernetes manifests (docker/k8s/): every file and both rendered kustomizations validated offline
against the Kubernetes schemas (kubernetes-validate ships them), strictly (an unknown field is an error),
and the properties the service relies on checked in the rendered objects."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import kubernetes_validate
import pytest
import yaml

ROOT = Path(__file__).resolve().parent.parent
K8S = ROOT / "docker" / "k8s"
VERSION = "1.33.0"  # a version current clusters run; the schemas are in the package, nothing is fetched
KUSTOMIZATIONS = [K8S / "base", K8S / "overlays" / "example"]


def render(directory: Path) -> list[dict]:
    kubectl = shutil.which("kubectl")
    if kubectl is None:
        pytest.skip("kubectl is not installed (it renders the kustomization: `kubectl kustomize`)")
    result = subprocess.run([kubectl, "kustomize", str(directory)], capture_output=True, text=True)
    assert result.returncode == 0, f"kubectl kustomize {directory} failed:\n{result.stderr}"
    return [doc for doc in yaml.safe_load_all(result.stdout) if doc]


def validate(doc: dict, where: str) -> None:
    try:
        kubernetes_validate.validate(doc, VERSION, strict=True)
    except kubernetes_validate.ValidationError as error:
        pytest.fail(f"{where}: {doc['kind']} {doc['metadata'].get('name')}: {error.message} at {list(error.path)}")


PATCHES = {K8S / "overlays" / "example" / "planner-resources.yaml"}  # partial by design; validated rendered
MANIFESTS = sorted(p for p in K8S.rglob("*.yaml") if p.name != "kustomization.yaml" and p not in PATCHES)


@pytest.mark.parametrize("path", MANIFESTS, ids=lambda p: str(p.relative_to(K8S)))
def test_every_manifest_file_is_valid(path):
    docs = [doc for doc in yaml.safe_load_all(path.read_text()) if doc]
    assert docs, f"{path} holds no object"
    for doc in docs:
        validate(doc, str(path.relative_to(ROOT)))


def test_the_validator_refuses_a_wrong_manifest():
    (deployment,) = yaml.safe_load_all((K8S / "base" / "deployment.yaml").read_text())
    deployment["spec"]["template"]["spec"]["containers"][0]["readinesProbe"] = {"grpc": {"port": 50051}}  # typo
    with pytest.raises(kubernetes_validate.ValidationError):
        kubernetes_validate.validate(deployment, VERSION, strict=True)


@pytest.mark.parametrize("directory", KUSTOMIZATIONS, ids=lambda p: p.name)
def test_the_kustomization_renders_valid_objects(directory):
    objects = render(directory)
    kinds = sorted(doc["kind"] for doc in objects)
    for doc in objects:
        validate(doc, f"kubectl kustomize {directory.relative_to(ROOT)}")
    expected = ["Deployment", "HorizontalPodAutoscaler", "PersistentVolumeClaim", "PodDisruptionBudget"]
    assert {*expected, "Service"} <= set(kinds) and kinds.count("Service") == 2, kinds


def by_kind(objects: list[dict], kind: str) -> list[dict]:
    return [doc for doc in objects if doc["kind"] == kind]


def env_of(container: dict) -> dict[str, str]:
    return {item["name"]: item.get("value") for item in container.get("env", [])}


def test_the_deployment_does_what_the_service_needs():
    objects = render(K8S / "base")
    (deployment,) = by_kind(objects, "Deployment")
    pod = deployment["spec"]["template"]["spec"]
    (container,) = pod["containers"]
    env = env_of(container)
    # Native gRPC probes on grpc.health.v1, and a startup probe long enough for load + warm-up.
    for probe in ("startupProbe", "readinessProbe", "livenessProbe"):
        assert container[probe]["grpc"]["port"] == 50051, probe
    startup = container["startupProbe"]
    assert startup["periodSeconds"] * startup["failureThreshold"] >= 120
    # Graceful termination longer than the server's own grace period.
    assert pod["terminationGracePeriodSeconds"] > float(env["COMPDIFFUSER_GRACE_SECONDS"])
    # Resources, non-root, read-only root filesystem (with a writable /tmp), models from a volume.
    assert {"cpu", "memory"} <= set(container["resources"]["requests"]) <= set(container["resources"]["limits"])
    assert env["COMPDIFFUSER_COMPUTE_THREADS"] == str(container["resources"]["limits"]["cpu"])
    assert pod["securityContext"]["runAsNonRoot"] is True
    assert container["securityContext"]["readOnlyRootFilesystem"] is True
    mounts = {m["mountPath"]: m for m in container["volumeMounts"]}
    assert mounts[env["COMPDIFFUSER_MODELS"]]["readOnly"] is True and "/tmp" in mounts
    volumes = {v["name"]: v for v in pod["volumes"]}
    claim = volumes[mounts[env["COMPDIFFUSER_MODELS"]]["name"]]["persistentVolumeClaim"]["claimName"]
    assert claim in {doc["metadata"]["name"] for doc in by_kind(objects, "PersistentVolumeClaim")}
    assert deployment["spec"]["template"]["metadata"]["annotations"]["prometheus.io/port"] == "9100"

    services = {doc["metadata"]["name"]: doc for doc in by_kind(objects, "Service")}
    assert services["planner"]["spec"]["type"] == "ClusterIP"
    assert services["planner-headless"]["spec"]["clusterIP"] == "None"
    labels = deployment["spec"]["template"]["metadata"]["labels"]
    for selector in [s["spec"]["selector"] for s in services.values()] + [
        doc["spec"]["selector"]["matchLabels"] for doc in by_kind(objects, "PodDisruptionBudget")
    ]:
        assert selector.items() <= labels.items(), selector  # every selector picks the planner pods
    (hpa,) = by_kind(objects, "HorizontalPodAutoscaler")
    assert hpa["spec"]["scaleTargetRef"]["name"] == deployment["metadata"]["name"]
    assert hpa["spec"]["metrics"][0]["resource"]["name"] == "cpu"


def test_the_example_overlay_changes_only_what_it_says():
    base = {(d["kind"], d["metadata"]["name"]): d for d in render(K8S / "base")}
    overlay = {(d["kind"], d["metadata"]["name"]): d for d in render(K8S / "overlays" / "example")}
    assert set(overlay) - set(base) == {("Namespace", "planning")}
    assert all(d["metadata"].get("namespace") == "planning" for k, d in overlay.items() if k[0] != "Namespace")
    deployment = overlay["Deployment", "planner"]
    (container,) = deployment["spec"]["template"]["spec"]["containers"]
    assert deployment["spec"]["replicas"] == 3 and container["image"].endswith(":0.9.0")
    env = env_of(container)
    assert env["COMPDIFFUSER_COMPUTE_THREADS"] == "4" == str(container["resources"]["limits"]["cpu"])
    base_env = env_of(base["Deployment", "planner"]["spec"]["template"]["spec"]["containers"][0])
    assert set(env) == set(base_env)  # the patch merged into the env list, it did not replace it
    assert overlay["HorizontalPodAutoscaler", "planner"]["spec"]["minReplicas"] == 3
