# One image for every PFC process (bench, fast loop, wind ID, recorder, tools).
# The Zenoh router is the separate eclipse/zenoh image (see docker-compose.yml).
FROM python:3.11-slim

# Native wheels exist for every dependency (numpy, scipy, h5py, eclipse-zenoh),
# so no compiler is needed; keep the image small and the layer cache useful:
# dependencies first (changes rarely), then the code.
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    MPLBACKEND=Agg \
    NUMBA_CACHE_DIR=/var/cache/pfc-numba

WORKDIR /app
COPY pyproject.toml README.md ./
COPY pfc_core ./pfc_core
COPY bench_sim ./bench_sim
COPY services ./services
RUN pip install .
# Compile the fast-loop kernels into the image (numba's cache, keyed by source path,
# mtime and CPU), so a container starts in seconds; from / so that the installed
# package is imported, as the `pfc` entry point does. Writable by the service user:
# on a host CPU other than the build host's numba compiles once more and caches it.
RUN cd / && python -c "from services.kernel_cache import precompile; precompile(range(1, 5))"
COPY configs ./configs

# Unprivileged user; recordings go to a volume (a new named volume takes /data's owner).
RUN useradd --create-home --uid 1000 pfc && mkdir -p /data && chown pfc /data \
    && chown -R pfc "$NUMBA_CACHE_DIR"
USER pfc
VOLUME ["/data"]

ENTRYPOINT ["pfc"]
CMD ["--help"]
