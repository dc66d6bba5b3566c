# treecore services: docker compose up --build        (API on http://localhost:8000)
# more workers:      docker compose up --build --scale worker=4
# Job folders live in the shared volume "jobs", mounted by the API and every worker.
x-treecore-env: &treecore-env
  TREECORE_REDIS_URL: redis://redis:6379/0
  TREECORE_DATA_DIR: /data/jobs
  TREECORE_API_TOKEN: ${TREECORE_API_TOKEN:-}
  TREECORE_VISIBILITY_TIMEOUT_S: ${TREECORE_VISIBILITY_TIMEOUT_S:-3600}

services:
  redis:
    image: redis:7-alpine
    # The job folders hold every job record, so Redis may lose everything (the workers
    # enqueue lost jobs again); the append-only file just spares that work on a restart.
    command: ["redis-server", "--appendonly", "yes"]
    volumes:
      - redis-data:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 20
    restart: unless-stopped

  api:
    build: .
    image: treecore:latest
    command: ["uvicorn", "service.app:app", "--host", "0.0.0.0", "--port", "8000", "--workers", "2"]
    environment:
      <<: *treecore-env
      # Two glibc malloc arenas instead of 8 per core: previews and GLBs render in anyio's
      # threads and the kernels' pool, each thread's arena kept what its renders freed. With
      # the heap trimmed after each render (service.files.release_heap) a burst of 48
      # previews and 4 GLBs left an API process at about 350 MB, not 480 (trimmed, 16
      # arenas) or 600-730 (neither); previews as fast. The workers keep glibc's default.
      MALLOC_ARENA_MAX: "2"
    volumes:
      - jobs:/data/jobs
    ports:
      - "${TREECORE_PORT:-8000}:8000"
    depends_on:
      redis:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=3)"]
      interval: 10s
      timeout: 5s
      retries: 5
    restart: unless-stopped

  worker:
    image: treecore:latest
    build: .
    # one task at a time per container; scale with --scale worker=N
    command: ["celery", "-A", "worker.app", "worker", "--loglevel=INFO", "--concurrency=1"]
    environment: *treecore-env
    volumes:
      - jobs:/data/jobs
    depends_on:
      redis:
        condition: service_healthy
    # a stage stopped by SIGTERM is redelivered (late acks), so no long grace is needed
    stop_grace_period: 30s
    restart: unless-stopped

volumes:
  jobs:
  redis-data:
