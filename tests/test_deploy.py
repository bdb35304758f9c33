"""The container deployment: docker-compose.yml, Dockerfile, configs/docker.toml.

There is no Docker engine on the test machines, so the compose file is checked
statically (every service runs a `pfc` command the package provides, with a
config file that exists and that points at the router service), and the same
topology — one router, every process a client of it — is run locally through
`pfc router` with real processes and real Zenoh.
"""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

yaml = pytest.importorskip("yaml")

REPO = Path(__file__).resolve().parents[1]
COMPOSE = REPO / "docker-compose.yml"
DOCKERFILE = REPO / "Dockerfile"
APP_DIR = "/app"  # WORKDIR in the Dockerfile


def _compose() -> dict:
    return yaml.safe_load(COMPOSE.read_text())


def _dockerfile_instructions() -> list[tuple[str, str]]:
    out = []
    for line in DOCKERFILE.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        word, _, rest = line.partition(" ")
        if word.isupper():
            out.append((word, rest.strip()))
    return out


def _entrypoint() -> list[str]:
    import json

    entry = [rest for word, rest in _dockerfile_instructions() if word == "ENTRYPOINT"]
    assert entry, "Dockerfile has no ENTRYPOINT"
    return json.loads(entry[-1])


def _command(service: dict) -> list[str]:
    cmd = service["command"]
    return shlex.split(cmd) if isinstance(cmd, str) else list(cmd)


def _pfc_services(compose: dict) -> dict[str, dict]:
    return {name: s for name, s in compose["services"].items() if "build" in s}


def _config_arg(argv: list[str]) -> str | None:
    if "--config" in argv:
        return argv[argv.index("--config") + 1]
    for a in argv:
        if a.startswith("--config="):
            return a.split("=", 1)[1]
    return None


def _host_path(container_path: str) -> Path:
    # The image copies the repository's configs/ to /app/configs; relative paths
    # resolve against WORKDIR /app.
    p = container_path
    if p.startswith(APP_DIR + "/"):
        p = p[len(APP_DIR) + 1 :]
    return REPO / p


def test_router_image_is_pinned_to_the_binding_release_line():
    from importlib.metadata import version

    image = _compose()["services"]["router"]["image"]
    m = re.fullmatch(r"eclipse/zenoh:(\d+)\.(\d+)\.(\d+)", image)
    assert m, f"router image {image!r} must be eclipse/zenoh pinned to an exact release"
    installed = version("eclipse-zenoh")
    binding = tuple(int(x) for x in installed.split(".")[:2])
    assert (int(m[1]), int(m[2])) == binding, f"router {image} vs eclipse-zenoh {installed}"


def test_dockerfile_builds_the_package_and_runs_pfc():
    instr = _dockerfile_instructions()
    assert instr[0][0] == "FROM"
    assert _entrypoint() == ["pfc"]
    copied = [rest.split()[0] for word, rest in instr if word == "COPY"]
    for src in copied:
        assert (REPO / src).exists(), f"Dockerfile copies {src}, which is not in the repository"
    for pkg in ("pfc_core", "bench_sim", "services", "configs", "pyproject.toml"):
        assert pkg in copied, f"Dockerfile does not copy {pkg}"
    assert any(word == "RUN" and "pip install ." in rest for word, rest in instr)


def test_dockerignore_keeps_the_code_in_the_build_context():
    ignored = {
        line.strip() for line in (REPO / ".dockerignore").read_text().splitlines()
        if line.strip() and not line.startswith("#")
    }
    for needed in ("pfc_core", "bench_sim", "services", "configs", "pyproject.toml", "README.md"):
        assert needed not in ignored


def test_every_service_runs_an_existing_pfc_subcommand_with_an_existing_config():
    from services.cli import build_parser
    from services.config import load_config

    compose = _compose()
    services = _pfc_services(compose)
    names = {_command(s)[:2][1] if _command(s)[0] == "serve" else _command(s)[0] for s in services.values()}
    # the four long-running processes of the system are all there
    assert {"bench", "fastloop", "windid", "recorder"} <= names
    parser = build_parser()
    for name, service in services.items():
        argv = _command(service)
        assert service.get("build", {}).get("dockerfile", "Dockerfile") == "Dockerfile"
        try:
            args = parser.parse_args(argv)
        except SystemExit as exc:  # argparse rejects an unknown subcommand/option this way
            pytest.fail(f"compose service {name!r}: `pfc {' '.join(argv)}` is not a valid command ({exc})")
        assert getattr(args, "handler", None), f"service {name!r}: `pfc {argv[0]}` has no handler"
        cfg_arg = _config_arg(argv)
        assert cfg_arg, f"service {name!r} passes no --config"
        path = _host_path(cfg_arg)
        assert path.is_file(), f"service {name!r}: config {cfg_arg} -> {path} does not exist"
        load_config(path)  # valid against the model tree


def test_docker_config_makes_every_process_a_client_of_the_router_service():
    from services.config import load_config

    import json

    import zenoh

    compose = _compose()
    router = compose["services"]["router"]
    router_cmd = _command(router)
    # zenohd runs the repository's router configuration, mounted read-only
    conf_path = router_cmd[router_cmd.index("-c") + 1]
    mount = next(v for v in router["volumes"] if v.split(":")[1] == conf_path)
    assert mount.endswith(":ro")
    rconf = zenoh.Config.from_file(str(REPO / mount.split(":")[0]))
    (listen,) = json.loads(rconf.get_json("listen/endpoints"))
    assert listen.startswith("tls/"), listen
    port = listen.rsplit(":", 1)[1]
    # the router's configuration names the files its secrets are mounted at
    targets = {s["target"] for s in router["secrets"]}
    tls = json.loads(rconf.get_json("transport/link/tls"))
    assert {tls["root_ca_certificate"], tls["listen_certificate"], tls["listen_private_key"],
            json.loads(rconf.get_json("transport/auth/usrpwd/dictionary_file"))} == targets
    for name, service in _pfc_services(compose).items():
        assert "router" in service.get("depends_on", []), f"{name} must start after the router"
        cfg = load_config(_host_path(_config_arg(_command(service))))
        assert cfg.zenoh.connect == [f"tls/router:{port}"], f"{name} must connect to the router only"
        assert cfg.zenoh.hub_listen == [], f"{name} must not listen: containers talk through the router"
        assert not cfg.zenoh.multicast_scouting  # containers get no multicast
        assert cfg.zenoh.auth == "on"
        # each container holds its own identity only (plus the observer's, for its health check)
        mine = {s["target"] for s in service["secrets"]}
        own = "operator" if name == "tools" else name
        assert f"{cfg.zenoh.credentials_dir}/{own}.json" in mine, (name, mine)
        assert mine <= {f"{cfg.zenoh.credentials_dir}/{own}.json", f"{cfg.zenoh.credentials_dir}/observer.json"}


def test_the_compose_topology_runs_locally_through_pfc_router(tmp_path, procs):
    """Router + clients, exactly as in docker-compose, with `pfc router` for the eclipse/zenoh image."""
    import json
    import time

    from conftest import free_port, small_config, wait_until, write_config
    from services import transport, wire
    from services.config import load_config

    from services.security import write_credentials

    port = free_port()
    cfg = small_config(port, loop=f"dep{time.monotonic_ns() % 10**8}")
    # the docker.toml zenoh section, with the router's host name replaced by loopback and the
    # credentials from `pfc credentials` in a local directory instead of the containers' secrets
    docker = load_config(REPO / "configs" / "docker.toml").zenoh
    creds = write_credentials(tmp_path / "secrets")
    cfg["zenoh"].update(mode=docker.mode, hub_listen=list(docker.hub_listen),
                        connect=[f"tls/127.0.0.1:{port}"], multicast_scouting=False, auth=docker.auth,
                        credentials_dir=str(creds))
    path = write_config(tmp_path / "deploy.toml", cfg)
    c = load_config(path)
    assert c.zenoh.mode == "client" and c.zenoh.hub_listen == [] and c.zenoh.auth == "on"
    procs.start("router", "--listen", f"tls/127.0.0.1:{port}", "--credentials-dir", str(creds), name="router")
    for name in ("bench", "fastloop", "windid", "recorder"):
        procs.start("serve", name, "--config", str(path), name=name)
    session = transport.open_session(c.zenoh, "pytest", timeout_s=20)  # a client too: retries until the router is up
    try:
        keys = wire.Keys(c.zenoh.loop)
        assert transport.wait_for_alive(session, keys, ["bench", "fastloop", "windid", "recorder"], timeout_s=30)
        sub = transport.ring_subscriber(session, keys.telemetry("residual"), capacity=1024)
        frames: list[int] = []

        def flowing():
            while (s := sub.try_recv()) is not None:
                frames.append(wire.decode_telemetry(s.payload, "residual").frame)
            return len(frames) >= 50

        wait_until(flowing, timeout_s=30, what="telemetry through the router")
        assert all(b > a for a, b in zip(frames, frames[1:]))
        # the services are connected to the router only: in client mode none of them listens
        for name in ("bench", "fastloop", "windid", "recorder"):
            zc = transport.zenoh_config(c.zenoh, name)
            assert json.loads(zc.get_json("mode")) == "client"
            assert json.loads(zc.get_json("listen/endpoints")) == []
            assert json.loads(zc.get_json("connect/endpoints")) == [f"tls/127.0.0.1:{port}"]
        st = transport.get_status(session, keys, "*")
        assert {"bench", "fastloop", "windid", "recorder"} <= set(st)
    finally:
        session.close()


# --------------------------------------------------------------------------- compose validity and health
def test_compose_file_is_valid_against_the_compose_specification():
    """Validated with the Compose Specification's JSON schema (as vendored by check-jsonschema)."""
    import json
    from importlib import resources

    jsonschema = pytest.importorskip("jsonschema")
    pytest.importorskip("check_jsonschema")
    schema = json.loads(
        resources.files("check_jsonschema.builtin_schemas.vendor").joinpath("compose-spec.json").read_text()
    )
    compose = _compose()
    errors = sorted(jsonschema.Draft7Validator(schema).iter_errors(compose), key=lambda e: list(e.path))
    assert not errors, "\n".join(f"{'/'.join(map(str, e.path))}: {e.message}" for e in errors)
    # the validator does fail on a broken file (a test that cannot fail is a defect)
    broken = dict(compose, services={"x": {"image": "a", "depends_on": {"y": {"condition": "healthy"}}}})
    assert list(jsonschema.Draft7Validator(schema).iter_errors(broken))


def test_compose_file_reads_in_compose_v1_too():
    # docker-compose v1 rejects a top-level `name:` (a Compose v2 addition)
    compose = _compose()
    assert "name" not in compose and "version" not in compose


def test_every_pfc_service_has_a_pfc_status_healthcheck_for_itself():
    from services.cli import build_parser
    from services.config import load_config

    parser = build_parser()
    for name, service in _pfc_services(_compose()).items():
        if name == "tools":
            continue
        hc = service.get("healthcheck")
        assert hc, f"{name} has no healthcheck"
        test = hc["test"]
        assert test[0] == "CMD" and test[1] == "pfc", f"{name}: healthcheck must run pfc, got {test}"
        args = parser.parse_args(test[2:])
        assert test[2] == "status" and args.service == name, f"{name}: healthcheck checks {args.service!r}"
        load_config(_host_path(_config_arg(test[2:])))
        assert _config_arg(test[2:]) == _config_arg(_command(service))


def test_dependencies_wait_for_health_and_recordings_are_a_named_volume():
    compose = _compose()
    services = compose["services"]
    for name, service in _pfc_services(compose).items():
        deps = service.get("depends_on", {})
        assert isinstance(deps, dict), f"{name}: depends_on needs conditions"
        for dep, cond in deps.items():
            want = "service_healthy" if "healthcheck" in services[dep] else "service_started"
            assert cond.get("condition") == want, f"{name} -> {dep}: {cond}"
    assert services["bench"]["depends_on"]["fastloop"]["condition"] == "service_healthy"
    vols = [v for s in services.values() for v in s.get("volumes", [])]
    assert "recordings:/data" in vols
    assert "recordings" in compose.get("volumes", {})
    # only the Zenoh port is published
    ports = [p for s in services.values() for p in s.get("ports", [])]
    assert ports == ["7447:7447"], ports


def test_pfc_status_service_exits_1_when_the_service_is_not_there(tmp_path):
    import subprocess
    import sys

    from conftest import free_port, small_config, write_config

    path = write_config(tmp_path / "none.toml", small_config(free_port(), loop="nobodyhere"))
    r = subprocess.run([sys.executable, "-m", "services.cli", "status", "--config", str(path), "--service",
                        "fastloop", "--timeout", "1", "--json"], cwd=REPO, capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 1, r.stdout + r.stderr
