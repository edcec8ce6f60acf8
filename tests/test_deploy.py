"""The container and deployment files say what the service needs (no cluster here)."""
from pathlib import Path

import pytest

yaml = pytest.importorskip("yaml")
ROOT = Path(__file__).resolve().parents[1]


def docs(name: str) -> list[dict]:
    return [d for d in yaml.safe_load_all((ROOT / "deploy" / name).read_text()) if d]


def test_dockerfile_runs_the_service_as_non_root_with_a_health_check():
    text = (ROOT / "Dockerfile").read_text()
    assert "torch==2.13.0" in text and "download.pytorch.org/whl/cpu" in text
    assert "USER 10001" in text and "HEALTHCHECK" in text and "/readyz" in text
    assert "EXPOSE 50051 8000" in text and 'CMD ["vinn", "serve"]' in text  # ports from VINN_* variables
    assert "VINN_HTTP_PORT" in text.split("HEALTHCHECK", 1)[1]  # the probe follows the port


def test_kubernetes_manifests():
    dep = docs("k8s/deployment.yaml")[0]
    c = dep["spec"]["template"]["spec"]["containers"][0]
    assert c["readinessProbe"]["grpc"]["port"] == 50051 and c["startupProbe"]["grpc"]["port"] == 50051
    assert {p["containerPort"] for p in c["ports"]} == {50051, 8000}
    assert dep["spec"]["template"]["spec"]["terminationGracePeriodSeconds"] > 20
    kinds = {d["kind"] for f in ("service.yaml", "hpa.yaml", "pdb.yaml", "configmap.yaml", "networkpolicy.yaml")
             for d in docs("k8s/" + f)}
    assert kinds == {"Service", "HorizontalPodAutoscaler", "PodDisruptionBudget", "ConfigMap", "NetworkPolicy"}
    assert "replicas" not in dep["spec"]  # the HPA owns the count
    assert docs("k8s/pdb.yaml")[0]["spec"] == {"maxUnavailable": 1, "selector": {"matchLabels": {"app": "vinn"}}}
    hpa = docs("k8s/hpa.yaml")[0]
    scaled_on = {m["pods"]["metric"]["name"] for m in hpa["spec"]["metrics"]}
    assert scaled_on == {"vinn_live_avatars", "vinn_clip_requests_in_flight"}
    adapter = yaml.safe_load((ROOT / "deploy/k8s/monitoring/prometheus-adapter-values.yaml").read_text())
    assert {r["name"]["as"] for r in adapter["rules"]["custom"]} == scaled_on  # the adapter serves both
    from vinn.service.metrics import Metrics
    exported = {m.name for m in Metrics().registry.collect()}
    assert scaled_on <= exported
    cm = docs("k8s/configmap.yaml")[0]["data"]
    from vinn.service.config import ServiceConfig
    fields = {f"VINN_{k.upper()}" for k in ServiceConfig.model_fields}
    assert set(cm) <= fields  # every setting the config map sets exists
    for env in (cm, docs("compose.yaml")[0]["services"]["vinn"]["environment"]):  # and passes its checks
        ServiceConfig(**{k.removeprefix("VINN_").lower(): v for k, v in env.items()})
    kust = yaml.safe_load((ROOT / "deploy/k8s/kustomization.yaml").read_text())
    assert all((ROOT / "deploy/k8s" / r).exists() for r in kust["resources"])
    compose = docs("compose.yaml")[0]
    assert compose["services"]["vinn"]["ports"] == ["127.0.0.1:50051:50051", "127.0.0.1:8000:8000"]


def _restricted(pod: dict) -> list[str]:
    """What the "restricted" Pod Security Standard (v1.30+) would refuse in a pod spec."""
    bad, psc = [], pod.get("securityContext", {})
    if pod.get("hostNetwork") or pod.get("hostPID") or pod.get("hostIPC"):
        bad.append("host namespaces")
    allowed_volumes = {"configMap", "csi", "downwardAPI", "emptyDir", "ephemeral", "persistentVolumeClaim",
                       "projected", "secret"}
    bad += [f"volume {v['name']}" for v in pod.get("volumes", []) if not set(v) - {"name"} <= allowed_volumes]
    for c in pod["containers"]:
        sc = c.get("securityContext", {})
        if sc.get("privileged") or sc.get("allowPrivilegeEscalation") is not False:
            bad.append(f"{c['name']}: privilege escalation")
        if sc.get("capabilities", {}).get("drop") != ["ALL"] or set(sc.get("capabilities", {}).get("add", [])) - {
                "NET_BIND_SERVICE"}:
            bad.append(f"{c['name']}: capabilities")
        if not sc.get("runAsNonRoot", psc.get("runAsNonRoot")) or sc.get("runAsUser", psc.get("runAsUser")) == 0:
            bad.append(f"{c['name']}: may run as root")
        seccomp = sc.get("seccompProfile", psc.get("seccompProfile", {})).get("type")
        if seccomp not in ("RuntimeDefault", "Localhost"):
            bad.append(f"{c['name']}: seccomp profile")
        if any("hostPort" in p for p in c.get("ports", [])):
            bad.append(f"{c['name']}: host port")
    return bad


@pytest.mark.parametrize("overlay", ["k8s", "k8s-secure"])
def test_the_kustomizations_build_validate_strictly_and_meet_restricted_pod_security(overlay, tmp_path):
    import shutil
    import subprocess

    kubectl = shutil.which("kubectl")
    validate = shutil.which("kubernetes-validate", path=str(Path(__import__("sys").executable).parent))
    if not (kubectl and validate):
        pytest.skip("kubectl (for kustomize) or kubernetes-validate is missing")
    built = subprocess.run([kubectl, "kustomize", str(ROOT / "deploy" / overlay)], capture_output=True, text=True,
                           check=True).stdout
    (tmp_path / "all.yaml").write_text(built)
    r = subprocess.run([validate, "--strict", "--quiet", str(tmp_path / "all.yaml")], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    resources = [d for d in yaml.safe_load_all(built) if d]
    dep = next(d for d in resources if d["kind"] == "Deployment")
    assert _restricted(dep["spec"]["template"]["spec"]) == []
    assert dep["spec"]["template"]["spec"]["containers"][0]["image"] == "registry.example.com/vinn:1.0.0"
    assert dep["spec"]["template"]["spec"]["containers"][0]["securityContext"]["readOnlyRootFilesystem"] is True


def test_generated_grpc_code_matches_the_proto(tmp_path):
    from grpc_tools import protoc
    args = ["protoc", f"-I{ROOT / 'protos'}", f"--python_out={tmp_path}", f"--grpc_python_out={tmp_path}",
            f"--pyi_out={tmp_path}", str(ROOT / "protos/vinn/v1/vinn.proto")]
    assert protoc.main(args) == 0
    gen = tmp_path / "vinn/v1"
    grpc_py = (gen / "vinn_pb2_grpc.py").read_text().replace("from vinn.v1 import vinn_pb2", "from . import vinn_pb2")
    committed = ROOT / "vinn/gen/vinn/v1"
    assert (gen / "vinn_pb2.py").read_text() == (committed / "vinn_pb2.py").read_text(), "run `make proto`"
    assert grpc_py == (committed / "vinn_pb2_grpc.py").read_text(), "run `make proto`"
