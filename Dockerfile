# barrel-tuner: the tuning service (`tuner serve`: HTTP API + embedded job workers).
#
#   docker build -t barrel-tuner .
#   docker run -p 8000:8000 -v tuner-data:/data barrel-tuner
#
# The job database (and the compiled-model cache) default to the /data volume; set
# TUNER_DATABASE_URL for PostgreSQL, TUNER_API_KEYS to require API keys, TUNER_WORKERS for the
# number of embedded workers. The health check probes port 8000 (the default of `serve`).
#
# The same image is a Dask worker for `tuner tune --dask` / `TUNER_DASK_ADDRESS` (docs/scale-out.md):
#   docker run --network host -v tuner-cache:/data barrel-tuner \
#     dask worker tcp://SCHEDULER:8786 --nthreads 1 --nworkers 4 --no-dashboard
# (it compiles each model once into /data/cache; the driver and every worker must run the same
# image, or at least the same barrel-tuner, casadi, dask/distributed and Python versions).

ARG PYTHON_IMAGE=python:3.11-slim-bookworm

# ---------------------------------------------------------------- builder: the wheel and a venv
FROM ${PYTHON_IMAGE} AS builder

ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONDONTWRITEBYTECODE=1

WORKDIR /src
RUN python -m venv /opt/venv

# dependencies first (cached as long as pyproject.toml is unchanged)
COPY pyproject.toml README* ./
RUN python -c "import tomllib; print('\n'.join(tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies']))" > requirements.txt \
 && /opt/venv/bin/pip install --no-cache-dir -r requirements.txt

COPY models ./models
COPY tuner ./tuner
COPY jobs ./jobs
COPY api ./api
RUN /opt/venv/bin/pip wheel --no-cache-dir --no-deps --wheel-dir /wheels . \
 && /opt/venv/bin/pip install --no-cache-dir --no-deps /wheels/barrel_tuner-*.whl

# ---------------------------------------------------------------- runtime
FROM ${PYTHON_IMAGE}

# gcc compiles the CasADi rollout to native code (~10x faster than CasADi's virtual machine, the
# fallback); build with --build-arg WITH_COMPILER=false for a smaller image without it.
ARG WITH_COMPILER=true
# hadolint ignore=DL3008
RUN if [ "$WITH_COMPILER" = "true" ]; then \
      apt-get update \
      && apt-get install -y --no-install-recommends gcc libc6-dev \
      && rm -rf /var/lib/apt/lists/*; \
    fi

ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    MPLBACKEND=Agg \
    MPLCONFIGDIR=/tmp/matplotlib \
    XDG_DATA_HOME=/data \
    TUNER_CACHE_DIR=/data/cache \
    TUNER_DATABASE_URL=sqlite:////data/jobs.db

RUN groupadd --system --gid 10001 tuner \
 && useradd --system --uid 10001 --gid tuner --home-dir /data --no-create-home \
      --shell /usr/sbin/nologin tuner \
 && mkdir -p /data \
 && chown tuner:tuner /data

COPY --from=builder /opt/venv /opt/venv
COPY examples /app/examples

WORKDIR /app
USER 10001:10001
VOLUME ["/data"]
EXPOSE 8000

HEALTHCHECK --interval=30s --timeout=5s --start-period=30s --retries=3 \
  CMD ["python", "-c", "import sys, urllib.request; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4).status == 200 else 1)"]

STOPSIGNAL SIGTERM
CMD ["tuner", "serve", "--host", "0.0.0.0"]
