#!/usr/bin/env bash
# Install what the tests need, start what they need, run the whole suite.
# Usage: bash scripts/test.sh [extra pytest args]
set -euo pipefail
cd "$(dirname "$0")/.."

python3 -m pip install --quiet --disable-pip-version-check -e ".[test]"

# The integration tests need a real Redis on 127.0.0.1:6379: use the machine's, else start one.
redis_up() { python3 -c "import redis,sys; redis.Redis(host='127.0.0.1', port=6379, socket_timeout=2).ping()" 2>/dev/null; }
if ! redis_up; then
  if ! command -v redis-server >/dev/null 2>&1; then
    echo "redis-server not found: installing it from Debian's packages" >&2
    (apt-get update -qq && apt-get install -y -qq redis-server) >/dev/null
  fi
  redis-server --daemonize yes --bind 127.0.0.1 --port 6379 --save "" --appendonly no
  for _ in $(seq 50); do redis_up && break; sleep 0.1; done
  redis_up || { echo "could not start redis-server on 127.0.0.1:6379" >&2; exit 1; }
fi

# The browser tests (tests/browser) need Debian's chromium and the node packages of tests/browser:
# installed only when missing; where they still are, those tests skip and say why.
if ! command -v chromium >/dev/null 2>&1; then
  echo "chromium not found: installing it from Debian's packages (browser tests)" >&2
  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium) >/dev/null 2>&1 \
    || echo "could not install chromium: the browser tests will skip" >&2
fi
if command -v npm >/dev/null 2>&1; then
  for pkg in playwright-core gltf-validator three; do
    if [ ! -f "tests/browser/node_modules/$pkg/package.json" ]; then
      (cd tests/browser && npm ci --no-audit --no-fund --loglevel=error) >/dev/null 2>&1 \
        || echo "npm ci in tests/browser failed: the browser tests will skip" >&2
      break
    fi
  done
fi

# On 2 cores BLAS threads fight numba's (scipy's lsqr ran 2.5x slower): one BLAS thread.
export OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
# --durations: the slowest tests named in every CI log, to keep the suite well under 15 minutes
exec python3 -m pytest -m "not slow" --durations=25 "$@" tests
