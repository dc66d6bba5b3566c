# One image for the API and the workers (docker-compose.yml runs both from it).
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    NUMBA_CACHE_DIR=/tmp/numba-cache \
    TREECORE_DATA_DIR=/data/jobs

# libgomp: OpenMP runtime used by the numba / OpenCV wheels
RUN apt-get update \
    && apt-get install -y --no-install-recommends libgomp1 \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /app

# dependencies first, in their own layer: a code change does not reinstall them
COPY pyproject.toml ./
RUN python -c "import subprocess, sys, tomllib; \
deps = tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies']; \
subprocess.check_call([sys.executable, '-m', 'pip', 'install', *deps])"

COPY . .
RUN test -f README.md || echo "# treecore" > README.md \
    && pip install --no-deps . \
    && useradd --create-home --uid 1000 treecore \
    && mkdir -p /data/jobs \
    && chown -R treecore:treecore /data

USER treecore
# compile every numba kernel into the image's cache (NUMBA_CACHE_DIR), so that a fresh
# worker's first job does not pay ~40 s for them (numba recompiles if the CPU differs)
RUN python -m treecore.warmup --all
EXPOSE 8000
CMD ["uvicorn", "service.app:app", "--host", "0.0.0.0", "--port", "8000"]
