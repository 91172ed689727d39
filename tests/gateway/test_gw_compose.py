"""docker-compose.yml and the Dockerfiles: services, ports, healthchecks, light images,
restart policies, non-root users."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import tomllib
from pathlib import Path

import pytest
import yaml
from gw_helpers import REPO

from cli.up import PREPARE_WORKERS
from gateway.config import GatewaySettings

COMPOSE = REPO / "docker-compose.yml"
PORTS = {"gateway": 8100, "rule": 8101, "mllm": 8102}
REPLICAS = {"mllm-2": 8103, "mllm-3": 8104}  # the `replicas` profile, host port each
THREE = "http://mllm:8102,http://mllm-2:8102,http://mllm-3:8102"
RESTARTS = {"unless-stopped", "on-failure", "always"}  # Docker restarts the exited container
UID = "10001"
MLLM_CPU_SHARES = 2  # the least weight Docker sets (cgroup v1 cpu.shares 2, v2 cpu.weight 1)


def interpolated(value: object) -> str:
    """A compose value with `${VAR:-default}` read as compose does with VAR unset."""
    return re.sub(r"\$\{[A-Z0-9_]+:-([^}]*)\}", r"\1", str(value))


@pytest.fixture(scope="module")
def services() -> dict:
    return yaml.safe_load(COMPOSE.read_text())["services"]


def dockerfile(service: dict) -> str:
    path = REPO / service["build"]["context"] / service["build"]["dockerfile"]
    assert path.is_file(), path
    return path.read_text()


def test_three_services_ports_and_readyz_healthchecks(services: dict) -> None:
    for name, port in PORTS.items():
        service = services[name]
        assert "profiles" not in service, f"{name} must start by default"
        assert any(str(p).endswith(f":{port}:{port}") for p in service["ports"]), name
        check = " ".join(service["healthcheck"]["test"])
        assert f"127.0.0.1:{port}/readyz" in check, name
        assert f"EXPOSE {port}" in dockerfile(service)
        assert "/readyz" in dockerfile(service)  # the image's own HEALTHCHECK


def test_light_images_do_not_pull_torch(services: dict) -> None:
    for name in ("rule", "gateway"):
        text = dockerfile(services[name])
        instructions = "\n".join(line for line in text.splitlines()
                                 if not line.lstrip().startswith("#"))
        # the only torch is the build's check that none came in
        assert "torch" not in instructions.replace("find_spec('torch')", ""), name
        assert "[mllm]" not in text and "pip install ." in text, name
    # and `pip install .` itself pulls neither
    base = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["dependencies"]
    assert not [d for d in base if d.startswith(("torch", "transformers"))]
    mllm = dockerfile(services["mllm"])
    assert 'pip install ".[mllm]"' in mllm and "torch==" in mllm


def test_jetson_profile(services: dict) -> None:
    jetson = services["mllm-jetson"]
    assert jetson["profiles"] == ["jetson"] and jetson["runtime"] == "nvidia"
    assert "mllm" in jetson["networks"]["default"]["aliases"]
    text = dockerfile(jetson)
    assert "ARG BASE_IMAGE=" in text and "igpu" in text and "FROM ${BASE_IMAGE}" in text
    assert "--no-deps ." in text  # keeps the base image's torch


def test_configuration_by_environment_is_valid(services: dict,
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    env = services["gateway"]["environment"]
    assert env["DUAL_AEB_GATEWAY_RULE_URL"] == "http://rule:8101"
    assert interpolated(env["DUAL_AEB_GATEWAY_MLLM_URLS"]) == "http://mllm:8102"
    assert services["gateway"]["depends_on"]["rule"]["condition"] == "service_healthy"
    for key, value in env.items():
        monkeypatch.setenv(key, interpolated(value))
    settings = GatewaySettings()  # every variable names a field, every value parses
    assert (settings.host, settings.port, settings.rule_url) == ("0.0.0.0", 8100,
                                                                 "http://rule:8101")
    assert settings.mllm_urls == ("http://mllm:8102",)
    assert settings.prepare_workers == PREPARE_WORKERS  # as `dual-aeb up` runs it
    monkeypatch.setenv("DUAL_AEB_GATEWAY_MLLM_URLS", THREE)  # the replicas profile's value
    assert len(GatewaySettings().mllm_urls) == 3
    for name, module, cls in (("rule", "services.rule_aeb.settings", "RuleServiceSettings"),
                              ("mllm", "services.mllm_aeb.config", "MLLMSettings")):
        settings_cls = getattr(pytest.importorskip(module), cls)
        for key, value in services[name]["environment"].items():
            monkeypatch.setenv(key, interpolated(value))
        loaded = settings_cls()
        assert (loaded.host, loaded.port) == ("0.0.0.0", PORTS[name])
        if name == "rule":
            assert loaded.workers == 1  # DUAL_AEB_RULE_WORKERS unset


def test_named_mllm_replicas_under_a_profile(services: dict) -> None:
    """mllm-2 and mllm-3: the `mllm` image and configuration, each its own host port, under
    the `replicas` profile, started once `mllm` (which builds the shared cache) is healthy."""
    mllm = services["mllm"]
    for name, host_port in REPLICAS.items():
        replica = services[name]
        assert replica["profiles"] == ["replicas"], name
        for key in ("build", "image", "environment", "volumes", "healthcheck", "restart"):
            assert replica[key] == mllm[key], (name, key)
        assert [str(p).rsplit(":", 2)[-2:] for p in replica["ports"]] == [[str(host_port),
                                                                           "8102"]]
        assert replica["depends_on"]["mllm"]["condition"] == "service_healthy"
    assert "replicas" not in str(services["gateway"].get("profiles", ""))


@pytest.mark.skipif(shutil.which("docker-compose") is None,
                    reason="Debian's docker-compose (v1) is not installed")
def test_docker_compose_config_validates() -> None:
    env = {k: v for k, v in os.environ.items() if not k.startswith("DUAL_AEB_")}
    for extra, urls in (([], None), (["--profile", "jetson"], None),
                        (["--profile", "replicas"], THREE)):
        done = subprocess.run(["docker-compose", "-f", str(COMPOSE), *extra, "config"],
                              capture_output=True, text=True, timeout=60, cwd=REPO,
                              env=env if urls is None else {**env,
                                                            "DUAL_AEB_GATEWAY_MLLM_URLS": urls})
        assert done.returncode == 0, done.stderr
        normalised = yaml.safe_load(done.stdout)["services"]
        assert {n for n, s in normalised.items() if "healthcheck" in s} >= set(PORTS)
        assert all(s["restart"] in RESTARTS for s in normalised.values())
        assert {n for n, s in normalised.items() if s.get("cpu_shares") == MLLM_CPU_SHARES} \
            == {n for n in normalised if n.startswith("mllm")}
        gateway_urls = normalised["gateway"]["environment"]["DUAL_AEB_GATEWAY_MLLM_URLS"]
        assert gateway_urls == (urls or "http://mllm:8102")
        if urls:
            assert set(REPLICAS) <= set(normalised)
            published = {str(p.get("published")) if isinstance(p, dict) else str(p)
                         for name in ("mllm", *REPLICAS) for p in normalised[name]["ports"]}
            assert len(published) == 3  # one host port each


def instructions(text: str) -> list[tuple[str, str]]:
    """(INSTRUCTION, rest) of a Dockerfile, continuation lines joined, comments dropped."""
    joined = re.sub(r"\\\n", " ", "\n".join(line for line in text.splitlines()
                                             if not line.lstrip().startswith("#")))
    return [(line.split(None, 1)[0].upper(), line.split(None, 1)[1]) for line in
            joined.splitlines() if line.strip()]


def test_every_mllm_container_yields_the_cpu_to_the_quick_path(services: dict) -> None:
    """As `dual-aeb up` ranks the MLLM below the quick path: the least CPU weight for every
    MLLM container (at which a waking rule-path thread preempts its threads at once, not at
    the next tick) and its threads at SCHED_IDLE, the defaults for the rule service and the
    gateway; and `docker-compose config` keeps it."""
    for name, service in services.items():
        if name.startswith("mllm"):
            assert service.get("cpu_shares") == MLLM_CPU_SHARES, name
            assert service["environment"]["DUAL_AEB_MLLM_CPU_IDLE"] == "true", name
        else:
            assert "cpu_shares" not in service, name


def test_every_service_restarts_and_the_gateway_never_waits_for_the_mllm(
        services: dict) -> None:
    """As `dual-aeb up` supervises: each service restarted on its own, the gateway started
    and kept whatever the MLLM does."""
    for name, service in services.items():
        assert service.get("restart") in RESTARTS, name
    for name, dep in services["gateway"].get("depends_on", {}).items():
        if name.startswith("mllm"):
            assert dep.get("condition", "service_started") == "service_started", name


def test_every_image_runs_as_a_fixed_non_root_uid_owning_what_it_writes(
        services: dict) -> None:
    for name, service in services.items():
        steps = instructions(dockerfile(service))
        users = [i for i, (op, _) in enumerate(steps) if op == "USER"]
        assert users, f"{name}: no USER, the image runs as root"
        assert steps[users[-1]][1].strip() == f"{UID}:{UID}", name  # numeric: checkable
        assert all(op != "RUN" for op, _ in steps[users[-1]:]), name  # USER after the build
        build = " ".join(rest for op, rest in steps if op == "RUN")
        assert f"useradd --system --uid {UID} --gid {UID}" in build, name
        written = {v.split(":", 1)[1] for v in service.get("volumes", [])}
        written |= {path for op, rest in steps if op == "VOLUME" for path in rest.split()}
        for path in written:
            assert f"chown {UID}:{UID} {path}" in build, (name, path)


def test_dockerfiles_exist_for_every_image() -> None:
    names = sorted(p.name for p in (REPO / "docker").glob("*.Dockerfile"))
    assert names == ["gateway.Dockerfile", "mllm-jetson.Dockerfile", "mllm.Dockerfile",
                     "rule.Dockerfile"]
    assert Path(REPO / "docker-compose.yml").is_file()
