"""Fixtures of the integration suite: a real Redis, real Celery worker processes, the API over
real HTTP (uvicorn), and small synthetic photo sets.

The machine's Redis on 127.0.0.1:6379 is used through databases 15 and 14 only (flushed;
``TREECORE_TEST_REDIS_PORT`` takes another port, so that two suites can run at once); tests
that restart Redis start their own ``redis-server`` on a free port. Workers run
``tests/integration/_worker.py`` (``celery -A worker.app worker`` plus the test-only switches
described there). Logs of every process go to the test's tmp folder and are printed when a
wait times out.
"""
from __future__ import annotations

import io
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import zipfile
from pathlib import Path
from typing import Callable, Optional

import httpx
import pytest
import redis

ROOT = Path(__file__).resolve().parents[2]
WORKER = Path(__file__).with_name("_worker.py")
REDIS_PORT = int(os.environ.get("TREECORE_TEST_REDIS_PORT", "6379"))
MAIN_REDIS_URL = f"redis://127.0.0.1:{REDIS_PORT}/15"
SECOND_REDIS_URL = f"redis://127.0.0.1:{REDIS_PORT}/14"
"""The databases of the suite: the shared stack's (15) and the validation tests' own (14)."""

FAST_ENV = {
    # a lost task comes back within seconds; a lost job is recovered within seconds
    "TREECORE_VISIBILITY_TIMEOUT_S": "12",
    "TREECORE_UNACKED_RESTORE_INTERVAL_S": "1",
    "TREECORE_RECOVERY_INTERVAL_S": "1",
    "TREECORE_RECOVERY_GRACE_S": "2",
    "TREECORE_PROGRESS_INTERVAL_S": "0.2",
    # the suite's cache is warm; test_pipeline checks the warm-up on a worker of its own
    "TREECORE_WARM_KERNELS_ON_START": "0",
    # small, quick jobs
    "TREECORE_PARAMS__RECONSTRUCT__GRID__LEVEL": "3",
    "TREECORE_PARAMS__PREVIEW_SIZE": "64",
}


# --------------------------------------------------------------------------- helpers
def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(cond: Callable[[], object], timeout: float, what: str, logs=(), every: float = 0.2):
    """Poll ``cond`` until it returns something truthy; fail with the process logs."""
    deadline = time.monotonic() + timeout
    while True:
        value = cond()
        if value:
            return value
        if time.monotonic() > deadline:
            tails = "\n".join(f"--- {p}\n{tail(p)}" for p in logs)
            pytest.fail(f"timed out after {timeout:.0f} s waiting for {what}\n{tails}")
        time.sleep(every)


def tail(path: Path, n: int = 60) -> str:
    try:
        return "\n".join(Path(path).read_text(errors="replace").splitlines()[-n:])
    except OSError:
        return "(no log)"


def leftovers(data_dir: Path) -> list[str]:
    """Everything under the data dir (a rejected upload must leave nothing)."""
    if not data_dir.exists():
        return []
    return sorted(str(p.relative_to(data_dir)) for p in data_dir.rglob("*"))


class Proc:
    """A subprocess with its log file; stopped politely, or killed with SIGKILL."""

    def __init__(self, args: list[str], env: dict, log: Path):
        self.args = args
        self.log = log
        self._fh = open(log, "ab")
        self.p = subprocess.Popen(args, env=env, cwd=ROOT, stdout=self._fh, stderr=subprocess.STDOUT,
                                  start_new_session=True)

    @property
    def pid(self) -> int:
        return self.p.pid

    def alive(self) -> bool:
        return self.p.poll() is None

    def kill9(self) -> None:
        if self.alive():
            os.killpg(self.p.pid, signal.SIGKILL)  # its own session: only this process tree
            self.p.wait(10)

    def stop(self, timeout: float = 10) -> None:
        if self.alive():
            try:
                os.killpg(self.p.pid, signal.SIGTERM)
                self.p.wait(timeout)
            except (subprocess.TimeoutExpired, ProcessLookupError):
                self.kill9()
        self._fh.close()


class RedisServer:
    """A throw-away redis-server that keeps nothing on disk, for tests that restart Redis."""

    def __init__(self, workdir: Path):
        self.port = free_port()
        self.workdir = workdir
        self.proc: Optional[Proc] = None
        self.url = f"redis://127.0.0.1:{self.port}/0"

    def start(self) -> "RedisServer":
        self.proc = Proc(["redis-server", "--port", str(self.port), "--bind", "127.0.0.1",
                          "--save", "", "--appendonly", "no", "--dir", str(self.workdir)],
                         dict(os.environ), self.workdir / f"redis-{self.port}.log")
        client = redis.Redis(port=self.port, socket_connect_timeout=0.5)
        wait_for(lambda: _pings(client), 10, f"redis-server on {self.port}", [self.proc.log])
        return self

    def stop(self) -> None:
        if self.proc is not None:
            self.proc.stop()
            self.proc = None

    def restart(self) -> None:
        self.stop()
        self.start()


def _pings(client: redis.Redis) -> bool:
    try:
        return bool(client.ping())
    except redis.RedisError:
        return False


def service_env(redis_url: str, data_dir: Path, **extra: str) -> dict:
    env = dict(os.environ)
    for key in [k for k in env if k.startswith("TREECORE_")]:
        del env[key]
    env.update(FAST_ENV)
    env.update({"TREECORE_REDIS_URL": redis_url, "TREECORE_DATA_DIR": str(data_dir),
                "PYTHONPATH": os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")]).rstrip(os.pathsep),
                "PYTHONUNBUFFERED": "1"})
    env.update({k: str(v) for k, v in extra.items()})
    return env


def start_worker(env: dict, logdir: Path, name: str, pool: str = "solo") -> Proc:
    """A worker process; ``pool="prefork"`` runs its tasks in one child process, which the
    worker replaces when it dies (as in production), instead of in the worker itself."""
    log = logdir / f"worker-{name}.log"
    options = ["--pool=prefork", "--concurrency=1"] if pool == "prefork" else ["--pool=solo"]
    proc = Proc([sys.executable, str(WORKER), "worker", *options, "--loglevel=INFO",
                 "-n", f"{name}@%h", "--without-gossip", "--without-mingle", "--without-heartbeat"],
                env, log)
    wait_for(lambda: "ready." in tail(log, 400) or not proc.alive(), 60, f"worker {name}", [log])
    assert proc.alive(), tail(log)
    return proc


def start_api(env: dict, logdir: Path, log_level: str = "warning") -> tuple[Proc, str]:
    port = free_port()
    log = logdir / f"api-{port}.log"
    proc = Proc([sys.executable, "-m", "uvicorn", "service.app:app", "--host", "127.0.0.1",
                 "--port", str(port), "--log-level", log_level], env, log)
    url = f"http://127.0.0.1:{port}"

    def up() -> bool:
        try:
            return httpx.get(url + "/healthz", timeout=2).status_code in (200, 503)
        except httpx.HTTPError:
            return not proc.alive()

    wait_for(up, 30, "the API", [log])
    assert proc.alive(), tail(log)
    return proc, url


class Stack:
    """Redis + data dir + workers + API, with the calls a test needs."""

    def __init__(self, redis_url: str, data_dir: Path, logdir: Path, **env: str):
        self.redis_url = redis_url
        self.data_dir = data_dir
        self.logdir = logdir
        self.env = service_env(redis_url, data_dir, **env)
        self.workers: list[Proc] = []
        self.api: Optional[Proc] = None
        self.url = ""
        self.client: Optional[httpx.Client] = None

    @property
    def logs(self) -> list[Path]:
        return [w.log for w in self.workers] + ([self.api.log] if self.api else [])

    def start_api(self) -> "Stack":
        self.api, self.url = start_api(self.env, self.logdir)
        self.client = httpx.Client(base_url=self.url, timeout=60)
        return self

    def start_worker(self, name: Optional[str] = None, pool: str = "solo") -> Proc:
        proc = start_worker(self.env, self.logdir, name or f"w{len(self.workers) + 1}", pool)
        self.workers.append(proc)
        return proc

    def close(self) -> None:
        if self.client is not None:
            self.client.close()
        for w in self.workers:
            w.stop()
        if self.api is not None:
            self.api.stop()

    # -------------------------------------------------------------- jobs
    def submit(self, photoset: Path) -> str:
        """Upload a photo set with its cameras; the new job's id."""
        r = upload(self.client, photo_files(photoset), cameras_bytes(photoset))
        assert r.status_code == 202, r.text
        return r.json()["id"]

    def job(self, job_id: str) -> dict:
        r = self.client.get(f"/jobs/{job_id}")
        assert r.status_code == 200, r.text
        return r.json()

    def wait_job(self, job_id: str, until: Callable[[dict], bool], timeout: float, what: str) -> dict:
        return wait_for(lambda: (lambda j: j if until(j) else None)(self.job(job_id)), timeout,
                        f"job {job_id}: {what}", self.logs, every=0.25)

    def wait_done(self, job_id: str, timeout: float = 120) -> dict:
        job = self.wait_job(job_id, lambda j: j["state"] in ("succeeded", "failed", "cancelled"),
                            timeout, "to finish")
        assert job["state"] == "succeeded", json.dumps(job, indent=1)[:3000] + "\n" + \
            "\n".join(tail(p) for p in self.logs)
        return job


# --------------------------------------------------------------------------- photo sets
def make_photoset(folder: Path, n: int = 6, size: int = 80) -> Path:
    """A small nerf_synthetic set (transforms_train.json + train/r_k.png RGBA)."""
    try:
        from treecore.synthetic import write_photoset
    except ImportError:
        return _lego_subset(folder, n, size)
    return write_photoset(folder, n_train=n, n_test=0, width=size, height=size, samples=1)


def _lego_subset(folder: Path, n: int, size: int) -> Path:
    import OpenImageIO as oiio

    src = ROOT.parent / "shared" / "data" / "lego-25"
    if not src.exists():
        pytest.skip("neither treecore.synthetic nor shared/data/lego-25 is available")
    meta = json.loads((src / "transforms_train.json").read_text())
    frames = meta["frames"][:n]
    (folder / "train").mkdir(parents=True)
    for frame in frames:
        name = Path(frame["file_path"]).name + ".png"
        buf = oiio.ImageBuf(str(src / "train" / name))
        small = oiio.ImageBufAlgo.resize(buf, roi=oiio.ROI(0, size, 0, size, 0, 1, 0, buf.nchannels))
        small.write(str(folder / "train" / name))
    (folder / "transforms_train.json").write_text(json.dumps(
        {"camera_angle_x": meta["camera_angle_x"], "frames": frames}))
    return folder


def photo_files(photoset: Path) -> list[tuple[str, bytes]]:
    return [(p.name, p.read_bytes()) for p in sorted((photoset / "train").glob("*.png"))]


def cameras_bytes(photoset: Path) -> bytes:
    return (photoset / "transforms_train.json").read_bytes()


def zip_of(entries: dict[str, bytes]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for name, data in entries.items():
            zf.writestr(name, data)
    return buf.getvalue()


def zipped_photoset(photoset: Path) -> bytes:
    """The set as a user zips its folder: ``tree/transforms_train.json`` + ``tree/train/*.png``."""
    entries = {"tree/transforms_train.json": cameras_bytes(photoset)}
    entries.update({f"tree/train/{n}": b for n, b in photo_files(photoset)})
    return zip_of(entries)


def upload(client: httpx.Client, photos: list[tuple[str, bytes]], cameras: Optional[bytes] = None,
           params: Optional[str] = None, cameras_name: str = "transforms_train.json",
           **kw) -> httpx.Response:
    files = [("photos", (name, data, "application/octet-stream")) for name, data in photos]
    if cameras is not None:
        files.append(("cameras", (cameras_name, cameras, "application/json")))
    data = {"params": params} if params is not None else None
    return client.post("/jobs", files=files, data=data, **kw)


# --------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="session")
def main_redis() -> str:
    """The machine's Redis (started when it does not answer), database 15, flushed."""
    client = redis.Redis.from_url(MAIN_REDIS_URL, socket_connect_timeout=1)
    if not _pings(client):
        if shutil.which("redis-server") is None:
            pytest.skip(f"no Redis on 127.0.0.1:{REDIS_PORT} and no redis-server binary")
        subprocess.run(["redis-server", "--daemonize", "yes", "--bind", "127.0.0.1", "--port",
                        str(REDIS_PORT), "--save", "", "--appendonly", "no"], check=True)
        wait_for(lambda: _pings(client), 10, f"redis on {REDIS_PORT}")
    client.flushdb()
    yield MAIN_REDIS_URL
    client.flushdb()


@pytest.fixture(scope="session")
def photoset(tmp_path_factory) -> Path:
    return make_photoset(tmp_path_factory.mktemp("photoset") / "tree", n=6, size=80)


@pytest.fixture(scope="session")
def stack(main_redis, tmp_path_factory) -> Stack:
    """One worker and the API on Redis database 15, shared by the end-to-end tests."""
    base = tmp_path_factory.mktemp("stack")
    s = Stack(main_redis, base / "jobs", base)
    try:
        s.start_worker("main")
        s.start_api()
        yield s
    finally:
        s.close()


@pytest.fixture
def own_redis(tmp_path) -> RedisServer:
    """A private redis-server on a free port (tests restart it)."""
    server = RedisServer(tmp_path).start()
    yield server
    server.stop()


@pytest.fixture
def own_stack(own_redis, tmp_path):
    """A stack on a private Redis; the test starts workers and the API as it needs."""
    stacks = []

    def make(**env: str) -> Stack:
        s = Stack(own_redis.url, tmp_path / "jobs", tmp_path, **env)
        stacks.append(s)
        return s

    yield make
    for s in stacks:
        s.close()
