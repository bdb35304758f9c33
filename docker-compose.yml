# Deployment across hosts: one Zenoh router + one container per PFC process.
#
# Every PFC service runs in client mode and connects to the router
# (configs/docker.toml: zenoh.connect = ["tcp/router:7447"]); the services never
# connect to each other, so they may run on different hosts as long as they can
# reach the router.  The router image is pinned to the same release line as the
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
# The same topology runs without Docker: `pfc router` then the `pfc serve ...`
# commands below with --config configs/docker.toml edited to tcp/127.0.0.1:7447
# (tests/test_deploy.py does exactly that).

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
    # Explicit listen endpoint, no scouting: containers get no multicast. No REST
    # plugin: nothing here needs it (add "--rest-http-port", "8000" and the port
    # mapping "8000:8000" to browse the router's admin space while debugging).
    command: ["-l", "tcp/0.0.0.0:7447", "--no-multicast-scouting"]
    ports:
      - "7447:7447"     # Zenoh: the one port clients on other hosts need
    restart: unless-stopped

  fastloop:
    <<: *pfc-service
    command: ["serve", "fastloop", "--config", "configs/docker.toml"]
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
      test: ["CMD", "pfc", "status", "--config", "configs/docker.toml", "--service", "fastloop", "--timeout", "5"]

  bench:
    <<: *pfc-service
    command: ["serve", "bench", "--config", "configs/docker.toml"]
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
      test: ["CMD", "pfc", "status", "--config", "configs/docker.toml", "--service", "bench", "--timeout", "5"]

  windid:
    <<: *pfc-service
    command: ["serve", "windid", "--config", "configs/docker.toml"]
    depends_on:
      router:
        condition: service_started
      fastloop:
        condition: service_healthy
    healthcheck:
      <<: *health
      test: ["CMD", "pfc", "status", "--config", "configs/docker.toml", "--service", "windid", "--timeout", "5"]

  recorder:
    <<: *pfc-service
    command: ["serve", "recorder", "--config", "configs/docker.toml"]
    depends_on:
      router:
        condition: service_started
    volumes:
      - recordings:/data
    healthcheck:
      <<: *health
      test: ["CMD", "pfc", "status", "--config", "configs/docker.toml", "--service", "recorder", "--timeout", "5"]

  # One-shot client for `pfc status`, `pfc swap pfc`, `pfc record ...`:
  #   docker compose run --rm tools status
  tools:
    <<: *pfc-service
    restart: "no"
    profiles: ["tools"]
    command: ["status", "--config", "configs/docker.toml"]
    depends_on:
      router:
        condition: service_started
      fastloop:
        condition: service_healthy
    volumes:
      - recordings:/data

volumes:
  recordings:
