# Deployment across hosts: one Zenoh router + one container per PFC process.
#
# Every PFC service runs in client mode and connects to the router
# (configs/docker.toml: zenoh.connect = ["tcp/router:7447"]); the services never
# connect to each other, so they may run on different hosts as long as they can
# reach the router.  The router image is pinned to the same release line as the
# Python binding (eclipse-zenoh 1.10.x in pyproject.toml).
#
#   docker compose up --build          # router, bench, fast loop, wind ID, recorder
#   docker compose run --rm tools status
#   docker compose run --rm tools record --frames 2000 /data/run.h5
#
# The same topology runs without Docker: `pfc router` then the `pfc serve ...`
# commands below with --config configs/docker.toml edited to tcp/127.0.0.1:7447
# (tests/test_deploy.py does exactly that).

name: pfc

x-pfc-service: &pfc-service
  build:
    context: .
    dockerfile: Dockerfile
  image: pfc-rtc:latest
  depends_on:
    - router
  restart: unless-stopped
  stop_signal: SIGTERM
  stop_grace_period: 10s
  environment:
    PYTHONUNBUFFERED: "1"

services:
  router:
    image: eclipse/zenoh:1.10.2
    # Explicit listen endpoint, no scouting: containers get no multicast.
    command: ["-l", "tcp/0.0.0.0:7447", "--no-multicast-scouting", "--rest-http-port", "8000"]
    ports:
      - "7447:7447"     # Zenoh, for clients on other hosts
      - "8000:8000"     # REST plugin (admin space, debugging)
    restart: unless-stopped

  bench:
    <<: *pfc-service
    command: ["serve", "bench", "--config", "configs/docker.toml"]

  fastloop:
    <<: *pfc-service
    command: ["serve", "fastloop", "--config", "configs/docker.toml"]

  windid:
    <<: *pfc-service
    command: ["serve", "windid", "--config", "configs/docker.toml"]

  recorder:
    <<: *pfc-service
    command: ["serve", "recorder", "--config", "configs/docker.toml"]
    volumes:
      - ./recordings:/data

  # One-shot client for `pfc status`, `pfc swap pfc`, `pfc record ...`:
  #   docker compose run --rm tools status
  tools:
    <<: *pfc-service
    restart: "no"
    profiles: ["tools"]
    command: ["status", "--config", "configs/docker.toml"]
    volumes:
      - ./recordings:/data
