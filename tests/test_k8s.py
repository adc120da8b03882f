"""deploy/k8s, checked offline: every overlay builds with kustomize, validates strictly against the Kubernetes schemas
(kubernetes-validate) and its ServiceMonitor against the Prometheus Operator's CRD kept in deploy/k8s/schemas, passes
checkov, and says what the README promises (probes, limits, non-root, GPUs, the shared topology).

kustomize and checkov live in .tools/ (``make install``: ``$(STAMPS)/k8s-tools``); missing, these tests fail and
say so, since ``make test`` installs them first."""

from __future__ import annotations

import json
import shutil
import subprocess
from functools import cache
from pathlib import Path

import jsonschema
import kubernetes_validate
import pytest
import yaml

ROOT = Path(__file__).resolve().parent.parent
K8S = ROOT / "deploy" / "k8s"
OVERLAYS = ("single-gpu", "fleet")
KUSTOMIZE = ROOT / ".tools" / "bin" / "kustomize"
CHECKOV = ROOT / ".tools" / "checkov" / "bin" / "checkov"
KUBERNETES_VERSION = "1.37.0"
CRD = K8S / "schemas" / "monitoring.coreos.com_servicemonitors.yaml"
# checkov's checks we do not meet, each with why; every other check must pass (offline checkov reports no
# severities, so "no high-severity issue" is held as "nothing fails but these").
CHECKOV_SKIPS = {
    # the images are built from this repository (deploy/docker) and pushed by the operator: pin their digests in
    # an overlay's `images:` (digest:) once pushed; the base cannot know them
    "CKV_K8S_43": "image digests",
    # ATT_SERVICE_TOKEN is how every service reads the token of its outbound hops (services/common/security.py);
    # it comes from a Secret, never from the manifest or a command line
    "CKV_K8S_35": "service token as an environment variable",
}


def _tool(path: Path) -> str:
    if not path.exists():
        pytest.fail(f"{path} is missing: `make install` builds it ($(STAMPS)/k8s-tools)")
    return str(path)


def build(directory: Path) -> list[dict]:
    done = subprocess.run(  # noqa: S603 - our own tool on our own folder
        [_tool(KUSTOMIZE), "build", str(directory)], capture_output=True, text=True, timeout=120, check=False
    )
    assert done.returncode == 0, f"kustomize build {directory}: {done.stderr}"
    return [doc for doc in yaml.safe_load_all(done.stdout) if doc]


@cache
def overlay(name: str) -> tuple[dict, ...]:
    return tuple(build(K8S / "overlays" / name))


def of_kind(docs: tuple[dict, ...] | list[dict], kind: str) -> dict[str, dict]:
    return {d["metadata"]["name"]: d for d in docs if d["kind"] == kind}


def _strict(schema: object) -> object:
    """The CRD's schema as the API server's strict field validation applies it: an object with ``properties`` and
    no x-kubernetes-preserve-unknown-fields takes no other field (the CRD itself only prunes them)."""
    if isinstance(schema, list):
        return [_strict(s) for s in schema]
    if not isinstance(schema, dict):
        return schema
    out = {k: _strict(v) for k, v in schema.items()}
    if (
        "properties" in schema
        and "additionalProperties" not in schema
        and not schema.get("x-kubernetes-preserve-unknown-fields")
    ):
        out["additionalProperties"] = False
    return out


@cache
def service_monitor_schema() -> dict:
    crd = yaml.safe_load(CRD.read_text())
    (version,) = [v for v in crd["spec"]["versions"] if v["name"] == "v1"]
    schema = _strict(version["schema"]["openAPIV3Schema"])
    assert isinstance(schema, dict)
    # apiVersion, kind and metadata are the API server's to check: metadata as ObjectMeta
    schema["properties"]["metadata"] = {"type": "object"}
    return schema


def validate(docs: tuple[dict, ...] | list[dict]) -> None:
    """Raises on the first resource that does not validate; ServiceMonitors against the CRD, the rest against
    Kubernetes' own schemas (a kind with no schema fails too: nothing passes unchecked)."""
    for doc in docs:
        name = f"{doc['kind']}/{doc['metadata']['name']}"
        if doc["kind"] == "ServiceMonitor":
            assert doc["apiVersion"] == "monitoring.coreos.com/v1", name
            jsonschema.validate(doc, service_monitor_schema())
            continue
        kubernetes_validate.validate(doc, KUBERNETES_VERSION, strict=True)


@pytest.mark.parametrize("name", OVERLAYS)
def test_overlay_validates_strictly(name):
    docs = overlay(name)
    validate(docs)
    assert set(of_kind(docs, "Deployment")) >= {"embedding", "scoring", "router", "gateway"}
    assert "monitoring.coreos.com/v1" in {d["apiVersion"] for d in docs}


def test_a_broken_manifest_fails_validation():
    """The checks above can fail: a misspelt field, a bad type, and a ServiceMonitor field the CRD lacks."""
    docs = [json.loads(json.dumps(d)) for d in overlay("fleet")]
    deployment = of_kind(docs, "Deployment")["gateway"]
    deployment["spec"]["template"]["spec"]["containers"][0]["readinessProbe"]["grpcc"] = {"port": 8081}
    with pytest.raises(kubernetes_validate.ValidationError, match="grpcc"):
        validate([deployment])
    deployment = of_kind([json.loads(json.dumps(d)) for d in overlay("fleet")], "Deployment")["gateway"]
    deployment["spec"]["replicas"] = "two"
    with pytest.raises(kubernetes_validate.ValidationError):
        validate([deployment])
    monitor = json.loads(json.dumps(of_kind(docs, "ServiceMonitor")["att"]))
    monitor["spec"]["endpoints"][0]["intervall"] = "15s"
    with pytest.raises(jsonschema.ValidationError, match="intervall"):
        validate([monitor])
    monitor = json.loads(json.dumps(of_kind(docs, "ServiceMonitor")["att"]))
    monitor["spec"]["endpoints"][0]["interval"] = "often"
    with pytest.raises(jsonschema.ValidationError):
        validate([monitor])


def test_a_broken_kustomization_fails_to_build(tmp_path):
    broken = tmp_path / "broken"
    shutil.copytree(K8S, broken / "k8s")
    shutil.copytree(K8S.parent / "grafana", broken / "grafana")
    patch = broken / "k8s" / "overlays" / "fleet" / "kustomization.yaml"
    patch.write_text(patch.read_text().replace("name: policy\n    count: 2", "name: polcy\n    count: 2"))
    done = subprocess.run(  # noqa: S603
        [_tool(KUSTOMIZE), "build", str(broken / "k8s" / "overlays" / "fleet")],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert done.returncode != 0 and "polcy" in done.stderr


def _containers(deployment: dict) -> list[dict]:
    return deployment["spec"]["template"]["spec"]["containers"]


@pytest.mark.parametrize("name", OVERLAYS)
def test_every_pod_is_hardened_probed_and_bounded(name):
    for deployment in of_kind(overlay(name), "Deployment").values():
        pod = deployment["spec"]["template"]["spec"]
        assert pod["securityContext"]["runAsNonRoot"] is True
        assert pod["automountServiceAccountToken"] is False
        for container in _containers(deployment):
            assert container["securityContext"]["readOnlyRootFilesystem"] is True
            assert container["securityContext"]["allowPrivilegeEscalation"] is False
            for probe in ("startupProbe", "readinessProbe", "livenessProbe"):
                assert container[probe]["grpc"]["port"] == 8081  # native gRPC probes, the health-only port
            assert "--server-health-port=8081" in container["args"]
            assert {"cpu", "memory"} <= set(container["resources"]["requests"])
            assert {"cpu", "memory"} <= set(container["resources"]["limits"])
            # TLS and tokens from Secrets on every server; never the insecure-network escape
            assert "--server-tls-dir=/run/att/tls" in container["args"]
            assert not any("allow-insecure-network" in a for a in container["args"])
        volumes = {v["name"]: v for v in pod["volumes"]}
        assert volumes["tls"]["secret"]["secretName"] == "att-tls"
        assert volumes["cache"]["persistentVolumeClaim"]["claimName"] == "att-cache"
    pdbs = of_kind(overlay(name), "PodDisruptionBudget")
    assert set(pdbs) == set(of_kind(overlay(name), "Deployment"))


def test_fleet_runs_models_on_gpus_and_the_rest_on_cpus():
    deployments = of_kind(overlay("fleet"), "Deployment")
    for model in ("embedding", "policy"):
        spec = deployments[model]["spec"]
        assert spec["replicas"] >= 2
        assert _containers(deployments[model])[0]["resources"]["limits"]["nvidia.com/gpu"] == 1
        assert spec["template"]["spec"]["nodeSelector"] == {"nvidia.com/gpu.present": "true"}
    for cpu in ("scoring", "router", "gateway"):
        assert "nvidia.com/gpu" not in _containers(deployments[cpu])[0]["resources"]["limits"]
    assert deployments["gateway"]["spec"]["replicas"] >= 2
    args = _containers(deployments["gateway"])[0]["args"]
    assert "--policy-target=dns:///policy:50055" in args
    services = of_kind(overlay("fleet"), "Service")
    assert services["policy"]["spec"]["clusterIP"] == "None"  # headless: dns:/// sees every policy pod
    assert services["gateway"]["spec"]["sessionAffinity"] == "ClientIP"


def test_single_gpu_serves_policy_from_the_embedding_pods():
    docs = overlay("single-gpu")
    deployments = of_kind(docs, "Deployment")
    assert "policy" not in deployments
    embedding = _containers(deployments["embedding"])[0]
    assert "--serve-policy" in embedding["args"]
    assert embedding["resources"]["limits"]["nvidia.com/gpu"] == 1
    gateway = _containers(deployments["gateway"])[0]["args"]
    assert "--policy-target=dns:///embedding:50052" in gateway  # one pool: first chunks where Embed ran
    policy = of_kind(docs, "Service")["policy"]
    assert policy["spec"]["selector"] == {"app.kubernetes.io/name": "embedding"}
    assert "clusterIP" not in policy["spec"]  # a headless Service would not map 50055 to the pods' 50052
    assert [p["targetPort"] for p in policy["spec"]["ports"]] == ["grpc"]


@pytest.mark.parametrize("name", OVERLAYS)
def test_gateway_args_parse_with_its_config_and_the_monitor_is_a_configmap_setting(name):
    """The gateway's args, with $(VAR) expanded from the att-config ConfigMap as the kubelet does, parse with its
    own config: the run-time monitor is off until ATT_MONITOR_BUNDLE names a bundle."""
    import re

    from att_wire.options import parse_config
    from services.gateway.config import GatewayServiceConfig

    docs = overlay(name)
    config_map = next(
        d for d in of_kind(docs, "ConfigMap").values() if d["metadata"]["name"].startswith("att-config")
    )
    args = _containers(of_kind(docs, "Deployment")["gateway"])[0]["args"]

    def expanded(env: dict) -> list[str]:
        return [re.sub(r"\$\((\w+)\)", lambda m: env[m.group(1)], a) for a in args]

    env = {**config_map["data"], "POD_NAME": "gateway-0"}
    config = parse_config(GatewayServiceConfig, expanded(env))
    assert config.monitor_bundle == "" and config.settings.on_alarm == "stop"
    env |= {"ATT_MONITOR_BUNDLE": "/var/cache/att/bundles/b1", "ATT_ON_ALARM": "log"}
    config = parse_config(GatewayServiceConfig, expanded(env))
    assert config.monitor_bundle == "/var/cache/att/bundles/b1" and config.settings.on_alarm == "log"


@pytest.mark.parametrize("name", OVERLAYS)
def test_grafana_dashboard_is_the_compose_file(name):
    (config_map,) = [d for d in overlay(name) if d["kind"] == "ConfigMap" and "att.json" in d.get("data", {})]
    assert config_map["data"]["att.json"] == (ROOT / "deploy" / "grafana" / "dashboard.json").read_text()


@pytest.mark.slow
@pytest.mark.parametrize("name", OVERLAYS)
def test_checkov_finds_nothing_but_the_listed_skips(name, tmp_path):
    rendered = tmp_path / f"{name}.yaml"
    rendered.write_text(yaml.safe_dump_all(overlay(name)))
    done = subprocess.run(  # noqa: S603
        [
            _tool(CHECKOV),
            "--file",
            str(rendered),
            "--framework",
            "kubernetes",
            "--skip-check",
            ",".join(CHECKOV_SKIPS),
            "--output",
            "json",
            "--quiet",
            "--compact",
        ],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    report = json.loads(done.stdout)
    failed = [(f["check_id"], f["resource"], f["check_name"]) for f in report["results"]["failed_checks"]]
    assert failed == [], failed
    assert report["summary"]["passed"] > 100
