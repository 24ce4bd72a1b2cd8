"""deploy/ as an operator uses it.

Always (make test): every manifest under deploy/kubernetes is valid against Kubernetes' own
schemas (kubernetes-validate, strict), the ConfigMap's server.json is a config ``xil serve``
accepts, and the Service, the Deployment and the config agree on labels and ports.

``-m deploy`` (make test-deploy, after scripts/build_images.sh built the slim and sim
images): ``podman kube play`` of the unchanged Deployment and ConfigMap brings its three
pods to SERVING on the model repository volume, a round-robin ``PolicyClient`` over the
pods' addresses (what the headless Service's DNS name resolves to) and Triton's own client
get the actions a local server of the same export gives, and ``podman kube down`` removes
them; then podman-compose runs deploy/compose.yaml (server + two simulator workers) to the
workers' reports. Podman does not emulate Services (FACTS: docs/scaling.md), so the pods'
addresses stand in for the Service's name.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from clients import PolicyClient
from tests.conftest import ROOT, SHIPPED_MODEL, under_ci
from xil_server.runtime.engine import load_engine
from xil_server.serving.config import ServerConfig
from xil_server.serving.server import PolicyServer

KUBE = ROOT / "deploy" / "kubernetes"
COMPOSE = ROOT / "deploy" / "compose.yaml"
PEERS_PYTHON = ROOT / ".venv-peers" / "bin" / "python"
# The Kubernetes release whose schemas the manifests are checked against.
KUBERNETES_VERSION = "1.31.0"


def documents(path: Path) -> list[dict[str, Any]]:
    return [doc for doc in yaml.safe_load_all(path.read_text()) if doc]


def manifest(kind: str) -> dict[str, Any]:
    found = [d for p in sorted(KUBE.glob("*.yaml")) for d in documents(p) if d["kind"] == kind]
    assert len(found) == 1, f"one {kind} under deploy/kubernetes, found {len(found)}"
    return found[0]


def server_json() -> dict[str, Any]:
    return json.loads(manifest("ConfigMap")["data"]["server.json"])


def server_container() -> dict[str, Any]:
    (container,) = manifest("Deployment")["spec"]["template"]["spec"]["containers"]
    return container


# ------------------------------------------------------------------ the manifests themselves


@pytest.mark.parametrize("path", sorted(KUBE.glob("*.yaml")), ids=lambda p: p.name)
def test_manifests_are_valid_kubernetes(path: Path) -> None:
    import kubernetes_validate

    for doc in documents(path):
        # Raises ValidationError naming the field; strict: unknown fields are errors too.
        kubernetes_validate.validate(doc, KUBERNETES_VERSION, strict=True)


def test_the_configmap_is_a_config_the_server_accepts(tmp_path: Path) -> None:
    raw = server_json()
    mounts = {m["name"]: m["mountPath"] for m in server_container()["volumeMounts"]}
    assert raw["models"] == mounts["models"], "the model repository is the mounted volume"
    # The server checks that the repository exists: here a directory stands in for the volume.
    config = ServerConfig.model_validate({**raw, "models": str(tmp_path)})
    assert config.host == "0.0.0.0", "a pod's server must listen beyond its loopback"
    assert config.max_connection_age_s is not None, "clients must re-resolve the Service name"
    assert server_container()["command"][-1] == mounts["config"] + "/server.json"


def test_service_and_probes_meet_the_server_where_it_listens() -> None:
    port = server_json()["port"]
    service, deployment = manifest("Service"), manifest("Deployment")
    assert service["spec"]["clusterIP"] == "None", "headless: clients balance per call"
    labels = deployment["spec"]["template"]["metadata"]["labels"]
    assert service["spec"]["selector"].items() <= labels.items()
    assert deployment["spec"]["selector"]["matchLabels"].items() <= labels.items()
    grpc_port = next(p for p in service["spec"]["ports"] if p["name"] == "grpc")
    assert grpc_port["targetPort"] == port
    metrics = next(p for p in service["spec"]["ports"] if p["name"] == "metrics")
    assert metrics["targetPort"] == server_json()["metrics_port"]
    for probe in ("readinessProbe", "livenessProbe", "startupProbe"):
        # Kubernetes' gRPC probe asks grpc.health.v1 for the overall service "".
        assert server_container()[probe]["grpc"] == {"port": port}, probe
    grace = deployment["spec"]["template"]["spec"]["terminationGracePeriodSeconds"]
    assert grace > server_json()["drain_s"], "SIGKILL must not cut the drain short"


# ------------------------------------------------------------------ podman


def podman_env(tmp: Path) -> dict[str, str]:
    """runc may not raise a container's rlimits past this host's, and podman's default asks
    for more; a containers.conf of the test's own caps them (podman reads CONTAINERS_CONF)."""
    conf = tmp / "containers.conf"
    conf.write_text(
        '[containers]\ndefault_ulimits = ["nofile=1024:1024", "nproc=1024:1024"]\n'
        '[engine]\nruntime = "runc"\n'
    )
    return {**os.environ, "CONTAINERS_CONF": str(conf)}


def run(command: list[str], env: dict[str, str], timeout: float = 300) -> str:
    done = subprocess.run(command, capture_output=True, text=True, env=env, timeout=timeout)
    assert done.returncode == 0, f"{' '.join(command)}: exit {done.returncode}\n{done.stderr}"
    return done.stdout


@pytest.fixture(scope="module")
def podman(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    """The podman environment, where podman runs containers; else the visible reason."""
    env = podman_env(tmp_path_factory.mktemp("podman"))
    if shutil.which("podman") is None:
        pytest.skip("podman is not installed (scripts/build_images.sh installs it)")
    for image in ("localhost/xil-server:slim", "localhost/xil-server:sim"):
        if subprocess.run(["podman", "image", "exists", image], env=env).returncode != 0:
            reason = f"no {image}: `make test-deploy` builds it (scripts/build_images.sh)"
            if under_ci():
                pytest.fail(f"{reason}; CI=true, so this fails instead of skipping")
            pytest.skip(reason)
    probe = subprocess.run(
        ["podman", "run", "--rm", "--network", "none", "localhost/xil-server:slim", "true"],
        capture_output=True,
        text=True,
        env=env,
    )
    if probe.returncode != 0:
        pytest.skip(f"podman cannot run containers here: {probe.stderr.strip()}")
    return env


@pytest.fixture(scope="module")
def onnx_export(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("export") / "lift-state-beso-onnx"
    xil = ROOT / ".venv" / "bin" / "xil"
    subprocess.run(
        [str(xil), "export", "--model", str(SHIPPED_MODEL), "--out", str(out)], check=True
    )
    return out


def pod_addresses(env: dict[str, str], port: int) -> list[str]:
    names = run(["podman", "pod", "ps", "--format", "{{.Name}}"], env).split()
    addresses = []
    for name in sorted(n for n in names if n.startswith("xil-policy-pod-")):
        infra = run(["podman", "pod", "inspect", "-f", "{{.InfraContainerID}}", name], env)
        ip = run(
            [
                "podman",
                "inspect",
                "-f",
                "{{range .NetworkSettings.Networks}}{{.IPAddress}}{{end}}",
                infra.strip(),
            ],
            env,
        )
        addresses.append(f"{ip.strip()}:{port}")
    return addresses


@pytest.fixture
def played(podman: dict[str, str], onnx_export: Path) -> Iterator[list[str]]:
    """The Deployment played with its ConfigMap, the xil-models volume holding the export;
    yields the pods' addresses. Always played down and its volumes removed."""
    env = podman
    deployment = str(KUBE / "deployment.yaml")
    volumes = ("xil-models", "xil-server-config")
    # What an interrupted earlier run may have left (podman refuses to play over it).
    subprocess.run(["podman", "kube", "down", deployment], env=env, capture_output=True)
    subprocess.run(["podman", "volume", "rm", "-f", *volumes], env=env, capture_output=True)
    run(["podman", "kube", "play", str(KUBE / "models-pvc.yaml")], env)
    try:
        volume = Path(
            run(["podman", "volume", "inspect", "-f", "{{.Mountpoint}}", "xil-models"], env).strip()
        )
        shutil.copytree(onnx_export, volume / onnx_export.name)
        run(["chown", "-R", "10001:10001", str(volume)], env)  # the image's xil user
        configmap = str(KUBE / "configmap.yaml")
        run(["podman", "kube", "play", "--configmap", configmap, deployment], env)
        try:
            yield pod_addresses(env, server_json()["port"])
        finally:  # the test plays it down itself; this is for a test that failed first
            subprocess.run(["podman", "kube", "down", deployment], env=env, capture_output=True)
    finally:
        subprocess.run(["podman", "volume", "rm", "-f", *volumes], env=env, capture_output=True)


def wait_serving(address: str, timeout_s: float = 120.0) -> None:
    subprocess.run(
        [
            str(ROOT / ".venv" / "bin" / "python"),
            str(ROOT / "scripts" / "container" / "healthcheck.py"),
            "--address",
            address,
            "--wait",
            str(timeout_s),
        ],
        check=True,
        timeout=timeout_s + 30,
    )


@pytest.mark.deploy
def test_kube_play_serves_predict_and_modelinfer(
    podman: dict[str, str], played: list[str], onnx_export: Path
) -> None:
    replicas = manifest("Deployment")["spec"]["replicas"]
    assert len(played) == replicas, f"{replicas} pods, played: {played}"
    for address in played:
        wait_serving(address)  # grpc.health.v1 "", what the manifest's probes ask
    name = onnx_export.name
    local = PolicyServer({name: load_engine(onnx_export)}, ServerConfig(port=0)).start()
    try:
        with PolicyClient(played) as pods, PolicyClient(local.target) as here:
            obs = {o.name: np.full(tuple(o.shape), 0.1, o.dtype) for o in pods.info.observations}
            assert pods.info.runtime == "onnxruntime"
            expected = here.predict(obs, seed=3).actions
            # Round-robin: consecutive calls land on every pod, each with the same answer.
            for _ in range(2 * replicas):
                np.testing.assert_allclose(pods.predict(obs, seed=3).actions, expected, atol=1e-5)
        if PEERS_PYTHON.exists():
            script = ROOT / "tests" / "peers" / "triton_client.py"
            triton = run(
                [str(PEERS_PYTHON), str(script), played[0], name, "--seed", "7"],
                {"PATH": "/usr/bin:/bin"},
                timeout=120,
            )
            got = json.loads(triton)
            assert (got["live"], got["ready"], got["model_ready"]) == (True, True, True)
            sent = {k: np.asarray(v, np.float32)[0] for k, v in got["observations"].items()}
            with PolicyClient(local.target) as here:
                expected = here.predict(sent, seed=7).actions
            np.testing.assert_allclose(np.asarray(got["actions"])[0], expected, atol=1e-5)
        elif under_ci():
            pytest.fail(".venv-peers (tritonclient) is not built; CI=true")
    finally:
        local.stop()
    # The manifest's resources reached the container.
    limits = server_container()["resources"]["limits"]
    memory = run(
        ["podman", "inspect", "-f", "{{.HostConfig.Memory}}", "xil-policy-pod-0-server"], podman
    )
    assert int(memory) == int(limits["memory"].removesuffix("Gi")) << 30
    run(["podman", "kube", "down", str(KUBE / "deployment.yaml")], podman)
    left = run(["podman", "pod", "ps", "--format", "{{.Name}}"], podman).split()
    assert not [n for n in left if n.startswith("xil-policy-pod-")], left


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.mark.deploy
def test_compose_runs_a_server_and_two_workers(podman: dict[str, str], tmp_path: Path) -> None:
    compose = [str(ROOT / ".venv" / "bin" / "podman-compose"), "-f", str(COMPOSE)]
    reports = tmp_path / "reports"
    reports.mkdir(mode=0o777)
    reports.chmod(0o777)  # the workers write as the image's xil user
    env = {
        **podman,
        "XIL_REPORTS": str(reports),
        "XIL_EPISODES": "2",
        "XIL_PUBLISH": f"127.0.0.1:{free_port()}",
    }
    config = yaml.safe_load(run([*compose, "config"], env))
    workers = sorted(s for s in config["services"] if s.startswith("sim-"))
    assert workers == ["sim-0", "sim-1"]
    run([*compose, "up", "-d"], env)
    try:
        deadline = time.monotonic() + 600
        for worker in workers:
            left = max(1, int(deadline - time.monotonic()))
            code = run(["podman", "wait", f"xil_{worker}_1"], env, timeout=left)
            logs = subprocess.run(
                ["podman", "logs", f"xil_{worker}_1"], capture_output=True, text=True, env=env
            )
            assert code.strip() == "0", f"{worker} exited {code.strip()}:\n{logs.stderr[-3000:]}"
    finally:
        subprocess.run([*compose, "down", "-t", "5"], env=env, capture_output=True)
    seeds = {}
    for worker in workers:
        report = json.loads((reports / f"{worker}.json").read_text())
        assert report["episodes"] == 2
        seeds[worker] = [e["seed"] for e in report["per_episode"]]
        assert report["successes"] >= 1, f"{worker}: the shipped Lift model failed every episode"
    assert seeds == {"sim-0": [100000, 100001], "sim-1": [200000, 200001]}
