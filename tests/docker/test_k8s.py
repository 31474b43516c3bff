"""docker/k8s/*.yaml against the Kubernetes schemas, offline, and against the server it deploys.

`kubernetes-validate` (a dev dependency) ships the API schemas of Kubernetes 1.25-1.37 inside the
package, so nothing is fetched. Strict mode: an unknown or misspelt field is an error, not ignored.
The rest checks what a schema cannot: that the probes, ports, flags and environment the manifests
name are the ones `pora serve` has.
"""

from __future__ import annotations

import copy
import shlex
from pathlib import Path
from typing import Any

import kubernetes_validate
import pytest
import yaml
from kubernetes_validate.utils import ValidationError

from service.api.settings import ServerSettings
from service.cli.main import build_parser

K8S = Path(__file__).parents[2] / "docker" / "k8s"
# The oldest release with GA gRPC probes (1.27), and the newest the package ships.
VERSIONS = ["1.27.0", kubernetes_validate.latest_version()]


def _docs() -> list[dict[str, Any]]:
    docs = []
    for path in sorted(K8S.glob("*.yaml")):
        docs += [d for d in yaml.safe_load_all(path.read_text()) if d]
    return docs


def _one(kind: str, name: str | None = None) -> dict[str, Any]:
    found = [d for d in _docs() if d["kind"] == kind and (name is None or d["metadata"]["name"] == name)]
    assert len(found) == 1, (kind, name, len(found))
    return found[0]


@pytest.mark.parametrize("version", VERSIONS)
def test_every_manifest_is_valid_kubernetes(version: str) -> None:
    docs = _docs()
    assert {d["kind"] for d in docs} >= {"Deployment", "Service", "HorizontalPodAutoscaler"}
    for doc in docs:
        kubernetes_validate.validate(doc, version, strict=True)


def test_the_validator_refuses_a_broken_manifest() -> None:
    """The check above can fail: a misspelt field and a wrong type are each refused."""
    dep = _one("Deployment")
    misspelt = copy.deepcopy(dep)
    misspelt["spec"]["template"]["spec"]["containers"][0]["readinessProbes"] = {}
    wrong_type = copy.deepcopy(dep)
    wrong_type["spec"]["replicas"] = "two"
    for bad in (misspelt, wrong_type):
        with pytest.raises(ValidationError):
            kubernetes_validate.validate(bad, VERSIONS[-1], strict=True)


def test_the_deployment_probes_and_serves_what_the_server_has() -> None:
    dep = _one("Deployment")
    pod = dep["spec"]["template"]["spec"]
    (c,) = pod["containers"]
    ports = {p["name"]: p["containerPort"] for p in c["ports"]}
    defaults = ServerSettings()
    assert ports == {"http": defaults.http_port, "grpc": defaults.grpc_port}
    assert c["readinessProbe"]["httpGet"] == {"path": "/readyz", "port": "http"}
    assert c["livenessProbe"]["httpGet"] == {"path": "/healthz", "port": "http"}
    assert c["startupProbe"]["grpc"] == {"port": ports["grpc"], "service": "pora.v1.PoraService"}
    assert {"cpu", "memory"} <= set(c["resources"]["requests"]) and {"cpu", "memory"} <= set(c["resources"]["limits"])
    # The command is one `pora serve` accepts, and every PORA_* variable is a setting it reads.
    argv = c["command"]
    assert argv[:2] == ["pora", "serve"], argv
    args = build_parser(argv[1:]).parse_args(argv[1:])
    assert args.host == "0.0.0.0" and args.drain_s is not None, shlex.join(argv)
    fields = {f"PORA_{name.upper()}" for name in ServerSettings.model_fields}
    assert {e["name"] for e in c["env"]} <= fields
    # The grace period covers the drain and the server's own shutdown grace.
    assert pod["terminationGracePeriodSeconds"] >= args.drain_s + defaults.shutdown_grace_s
    labels = dep["spec"]["template"]["metadata"]["labels"]
    assert dep["spec"]["selector"]["matchLabels"].items() <= labels.items()


def test_services_and_autoscaler_point_at_the_deployment() -> None:
    dep = _one("Deployment")
    labels = dep["spec"]["template"]["metadata"]["labels"]
    names = {p["name"] for p in dep["spec"]["template"]["spec"]["containers"][0]["ports"]}
    services = [d for d in _docs() if d["kind"] == "Service"]
    assert services
    for svc in services:
        assert svc["spec"]["selector"].items() <= labels.items()
        assert {p["targetPort"] for p in svc["spec"]["ports"]} <= names
    assert _one("Service", "pora-grpc")["spec"]["clusterIP"] == "None"  # one DNS record per replica
    hpa = _one("HorizontalPodAutoscaler")
    assert hpa["spec"]["scaleTargetRef"] == {"apiVersion": "apps/v1", "kind": "Deployment", "name": "pora"}
    assert hpa["spec"]["minReplicas"] >= 2 and hpa["spec"]["maxReplicas"] > hpa["spec"]["minReplicas"]
    (metric,) = hpa["spec"]["metrics"]
    assert metric["resource"]["name"] == "cpu"
