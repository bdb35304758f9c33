# One image for every PFC process (bench, fast loop, wind ID, recorder, tools).
# The Zenoh router is the separate eclipse/zenoh image (see docker-compose.yml).
FROM python:3.11-slim

# Native wheels exist for every dependency (numpy, scipy, h5py, eclipse-zenoh),
# so no compiler is needed; keep the image small and the layer cache useful:
# dependencies first (changes rarely), then the code.
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    MPLBACKEND=Agg

WORKDIR /app
COPY pyproject.toml README.md ./
COPY pfc_core ./pfc_core
COPY bench_sim ./bench_sim
COPY services ./services
RUN pip install .
COPY configs ./configs

# Unprivileged user; recordings go to a mounted volume.
RUN useradd --create-home --uid 1000 pfc && mkdir -p /data && chown pfc /data
USER pfc
VOLUME ["/data"]

ENTRYPOINT ["pfc"]
CMD ["--help"]
