"""docker-compose.yml, deploy/kuberay.yaml and deploy/slurm.sh, checked against the real command-line parsers (no
Docker engine, Kubernetes or SLURM runs here)."""

from __future__ import annotations

import argparse
import re
import shlex
import subprocess
from pathlib import Path

import pytest
import yaml

from agent_client.cli import build_parser as agent_parser
from prediction_server.cli import build_parser as predictor_parser
from protocol.health import build_parser as health_parser
from simulator_server.cli import build_parser as simulator_parser

ROOT = Path(__file__).resolve().parent.parent
COMPOSE = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
PARSERS = {"simulator-server": simulator_parser, "prediction-server": predictor_parser, "agent-client": agent_parser}


def interpolate(arg: str, env: dict[str, str]) -> str:
    """Compose's `${VAR:-default}`: the variable's value from `env`, else the default."""
    return re.sub(r"\$\{(\w+):-([^}]*)\}", lambda m: env.get(m.group(1), m.group(2)), arg)


def parse(command: list[str], env: dict[str, str] | None = None) -> argparse.Namespace:
    """Parse a service's command with the program's own parser (a bad command exits: the test fails)."""
    program, *args = (interpolate(a, env or {}) for a in command)
    return PARSERS[program]().parse_args(args)


def test_the_three_services_exist_and_build_from_one_dockerfile() -> None:
    services = COMPOSE["services"]
    assert set(services) == {"simulator", "predictor", "agent"}
    assert all(s["build"] == "." for s in services.values())
    assert (ROOT / "Dockerfile").exists()


def test_every_service_passes_tls_and_the_access_token_through_off_by_default() -> None:
    from protocol.security import ACCESS_TOKEN_ENV, TLS_CA_ENV, TLS_CERT_ENV, TLS_KEY_ENV

    for name, service in COMPOSE["services"].items():
        env = service["environment"]
        for key in (ACCESS_TOKEN_ENV, TLS_CERT_ENV, TLS_KEY_ENV, TLS_CA_ENV):
            assert env[key] == f"${{{key}:-}}", (name, key)  # empty unless the user sets it: plaintext, no token


def test_server_commands_parse_and_listen_on_all_interfaces() -> None:
    services = COMPOSE["services"]
    sim = parse(services["simulator"]["command"])
    pred = parse(services["predictor"]["command"])
    assert sim.command == "serve" and sim.host == "0.0.0.0" and sim.workers >= 1
    assert pred.command == "serve" and pred.host == "0.0.0.0"
    assert (ROOT / pred.model).exists(), "the predictor serves the shipped model"
    # model control beyond loopback goes with the token, which both the predictor and the agent get
    assert pred.model_control
    for name in ("predictor", "agent"):
        assert services[name]["environment"]["ACTIVENAV_CONTROL_TOKEN"] == "${ACTIVENAV_CONTROL_TOKEN:-}"


def test_every_shipped_model_can_be_chosen_with_task() -> None:
    services = COMPOSE["services"]
    shipped = sorted(p.stem for p in (ROOT / "models").glob("*.safetensors"))
    assert "reach_flag" in shipped
    for task in shipped:
        pred = parse(services["predictor"]["command"], {"TASK": task})
        agent = parse(services["agent"]["command"], {"TASK": task})
        assert (ROOT / pred.model).exists() and agent.task == task


def test_agent_command_parses_and_points_at_the_services() -> None:
    services = COMPOSE["services"]
    agent = parse(services["agent"]["command"])
    sim, pred = parse(services["simulator"]["command"]), parse(services["predictor"]["command"])
    assert agent.command == "evaluate"
    assert agent.sim == f"simulator:{sim.port}" and agent.predictor == f"predictor:{pred.port}"
    assert "container_name" not in services["agent"] and "ports" not in services["agent"], "must scale"
    assert services["agent"]["depends_on"]["simulator"]["condition"] == "service_healthy"


@pytest.mark.parametrize(("service", "kind"), [("simulator", "simulator"), ("predictor", "predictor")])
def test_health_checks_use_hello_on_the_served_port(service: str, kind: str) -> None:
    entry = COMPOSE["services"][service]
    test = entry["healthcheck"]["test"]
    assert test[:4] == ["CMD", "python", "-m", "protocol.health"]
    health = health_parser().parse_args(test[4:])
    assert health.expect == kind
    assert health.address.endswith(f":{parse(entry['command']).port}")


def test_the_kuberay_manifest_runs_the_image_with_ray_and_a_job_that_parses() -> None:
    from activenav_research.cli import build_parser as research_parser

    cluster, job = yaml.safe_load_all((ROOT / "deploy" / "kuberay.yaml").read_text())
    assert cluster["kind"] == "RayCluster" and job["kind"] == "RayJob"
    groups = [cluster["spec"]["headGroupSpec"], *cluster["spec"]["workerGroupSpecs"]]
    for group in groups:
        (container,) = group["template"]["spec"]["containers"]
        assert container["image"] == "activenav:ray"  # the Dockerfile with EXTRAS=ray
        assert {"name": "shared", "mountPath": "/shared"} in container["volumeMounts"]
    assert job["spec"]["clusterSelector"]["ray.io/cluster"] == cluster["metadata"]["name"]
    program, *argv = shlex.split(job["spec"]["entrypoint"])
    args = research_parser().parse_args(argv)
    assert program == "activenav-research" and args.ray == "auto" and args.out.startswith("/shared/")
    assert "EXTRAS" in (ROOT / "Dockerfile").read_text()


def test_the_slurm_recipe_starts_ray_and_runs_an_experiment_on_it() -> None:
    from activenav_research.cli import build_parser as research_parser

    script = (ROOT / "deploy" / "slurm.sh").read_text()
    assert subprocess.run(["bash", "-n", str(ROOT / "deploy" / "slurm.sh")]).returncode == 0
    assert "ray start --head" in script and 'ray start --address="$head:$port"' in script
    (line,) = [x for x in script.splitlines() if x.startswith("activenav-research")]
    args = research_parser().parse_args(shlex.split(line)[1:])
    assert args.ray == "auto" and args.command == "reproduce"
