# Deployment across hosts: one Zenoh router + one container per PFC process.
#
# Every PFC service runs in client mode and connects to the router
# (configs/docker.toml: zenoh.connect = ["tls/router:7447"]); the services never
# connect to each other, so they may run on different hosts as long as they can
# reach the router.
#
# Security (docs/SECURITY.md): every link is mutually authenticated TLS plus
# Zenoh's user/password check, and the router applies the system's access-control
# list (configs/zenoh-router.json5). Make the credentials first, readable by the
# image's user (uid 1000):
#
#   pfc credentials secrets --host router [--host rtc1.example.org]
#   sudo chown -R 1000 secrets        # only if your uid is not 1000
#
# Each container gets only its own identity (plus observer.json for its health
# check); the tools container gets operator.json.  The router image is pinned to the same release line as the
# Python binding (eclipse-zenoh 1.10.x in pyproject.toml).
#
# Compose v2 (`docker compose`, the Compose Specification); the file has no
# top-level `name:` so that docker-compose v1 (>= 1.28: profiles, depends_on
# conditions) reads it too. Project name: the directory's, or `-p pfc`.
#
#   docker compose up --build -d       # router, fast loop, bench, wind ID, recorder
#   docker compose ps                  # every PFC service reports healthy once it answers
#   docker compose run --rm tools status
#   docker compose run --rm tools record --frames 2000 /data/run.h5
#
# Health: each PFC service is healthy when `pfc status --service NAME` finds it
# alive and answering over Zenoh (exit status 0); the bench, the wind ID and the
# tools start only once the fast loop is healthy. The first start of a container
# loads the kernels the image compiled at build time (numba recompiles once if
# the host's CPU differs from the build host's: start_period covers it).
#
# Recordings go to the named volume `recordings` (mounted at /data, owned by the
# image's user uid 1000, so the recorder can write). Copy a file out with
#   docker compose cp recorder:/data/run.h5 .
# or bind a host directory instead: `mkdir -p recordings && sudo chown 1000 recordings`
# and replace `recordings:/data` by `./recordings:/data`.
#
# The same topology runs without Docker: `pfc router --credentials-dir secrets` then
# the `pfc serve ...` commands below with --config configs/docker.toml edited to
# tls/127.0.0.1:7447 and credentials_dir = "secrets" (tests/test_deploy.py does that).

x-pfc-service: &pfc-service
  build:
    context: .
    dockerfile: Dockerfile
  image: pfc-rtc:latest
  restart: unless-stopped
  stop_signal: SIGTERM
  stop_grace_period: 10s
  environment:
    PYTHONUNBUFFERED: "1"

x-health: &health
  interval: 10s
  timeout: 10s
  retries: 3
  start_period: 90s

services:
  router:
    image: eclipse/zenoh:1.10.2
    # TLS with client certificates, user/password and the ACL on tls/0.0.0.0:7447, no
    # scouting (containers get no multicast), no REST plugin (an unauthenticated HTTP
    # door to the admin space: not here).
    command: ["-c", "/etc/pfc/zenoh-router.json5"]
    volumes:
      - ./configs/zenoh-router.json5:/etc/pfc/zenoh-router.json5:ro
    secrets:
      - {source: pfc_users, target: /run/secrets/pfc/users.txt}
      - {source: pfc_ca, target: /run/secrets/pfc/ca.pem}
      - {source: pfc_router_cert, target: /run/secrets/pfc/router.pem}
      - {source: pfc_router_key, target: /run/secrets/pfc/router.key}
    ports:
      - "7447:7447"     # Zenoh over TLS: the one port clients on other hosts need
    restart: unless-stopped

  fastloop:
    <<: *pfc-service
    command: ["serve", "fastloop", "--config", "configs/docker.toml"]
    secrets:
      - {source: pfc_fastloop, target: /run/secrets/pfc/fastloop.json}
      - {source: pfc_observer, target: /run/secrets/pfc/observer.json}
    # the frame path runs under SCHED_FIFO ([scheduling] realtime, docs/ARCHITECTURE.md): the image's
    # user (uid 1000) may do so up to this rtprio limit; without it the service says so and runs normal
    ulimits:
      rtprio: 99
    cap_add: [SYS_NICE]
    depends_on:
      router:
        condition: service_started
    healthcheck:
      <<: *health
      test: ["CMD", "pfc", "status", "--config", "configs/docker.toml", "--service", "fastloop", "--timeout", "5",
             "--credentials", "/run/secrets/pfc/observer.json"]

  bench:
    <<: *pfc-service
    command: ["serve", "bench", "--config", "configs/docker.toml"]
    secrets:
      - {source: pfc_bench, target: /run/secrets/pfc/bench.json}
      - {source: pfc_observer, target: /run/secrets/pfc/observer.json}
    # the frame path runs under SCHED_FIFO ([scheduling] realtime, docs/ARCHITECTURE.md): the image's
    # user (uid 1000) may do so up to this rtprio limit; without it the service says so and runs normal
    ulimits:
      rtprio: 99
    cap_add: [SYS_NICE]
    depends_on:
      router:
        condition: service_started
      fastloop:
        condition: service_healthy
    healthcheck:
      <<: *health
      test: ["CMD", "pfc", "status", "--config", "configs/docker.toml", "--service", "bench", "--timeout", "5",
             "--credentials", "/run/secrets/pfc/observer.json"]

  windid:
    <<: *pfc-service
    command: ["serve", "windid", "--config", "configs/docker.toml"]
    secrets:
      - {source: pfc_windid, target: /run/secrets/pfc/windid.json}
      - {source: pfc_observer, target: /run/secrets/pfc/observer.json}
    depends_on:
      router:
        condition: service_started
      fastloop:
        condition: service_healthy
    healthcheck:
      <<: *health
      test: ["CMD", "pfc", "status", "--config", "configs/docker.toml", "--service", "windid", "--timeout", "5",
             "--credentials", "/run/secrets/pfc/observer.json"]

  recorder:
    <<: *pfc-service
    command: ["serve", "recorder", "--config", "configs/docker.toml"]
    secrets:
      - {source: pfc_recorder, target: /run/secrets/pfc/recorder.json}
      - {source: pfc_observer, target: /run/secrets/pfc/observer.json}
    depends_on:
      router:
        condition: service_started
    volumes:
      - recordings:/data
    healthcheck:
      <<: *health
      test: ["CMD", "pfc", "status", "--config", "configs/docker.toml", "--service", "recorder", "--timeout", "5",
             "--credentials", "/run/secrets/pfc/observer.json"]

  # One-shot client for `pfc status`, `pfc swap pfc`, `pfc record ...`:
  #   docker compose run --rm tools status
  tools:
    <<: *pfc-service
    restart: "no"
    profiles: ["tools"]
    command: ["status", "--config", "configs/docker.toml"]
    environment:
      PYTHONUNBUFFERED: "1"
      PFC_CREDENTIALS: /run/secrets/pfc/operator.json
    secrets:
      - {source: pfc_operator, target: /run/secrets/pfc/operator.json}
    depends_on:
      router:
        condition: service_started
      fastloop:
        condition: service_healthy
    volumes:
      - recordings:/data

volumes:
  recordings:

# made by `pfc credentials secrets --host router` (mode 0600; see the top of this file)
secrets:
  pfc_users: {file: ./secrets/users.txt}
  pfc_ca: {file: ./secrets/ca.pem}
  pfc_router_cert: {file: ./secrets/router.pem}
  pfc_router_key: {file: ./secrets/router.key}
  pfc_fastloop: {file: ./secrets/fastloop.json}
  pfc_bench: {file: ./secrets/bench.json}
  pfc_windid: {file: ./secrets/windid.json}
  pfc_recorder: {file: ./secrets/recorder.json}
  pfc_operator: {file: ./secrets/operator.json}
  pfc_observer: {file: ./secrets/observer.json}
