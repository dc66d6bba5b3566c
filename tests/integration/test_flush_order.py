"""A stage's files are on the disk before the (durable) job record says the stage is done,
seen in the system calls of a real worker (traced with strace) running a real job: after a
power cut, a record that says done must not name files that are empty or gone, for no run
will make them again (a view the record marks done is skipped, and the textures stage
computes only the views whose file is missing, not one that is there but empty)."""
from __future__ import annotations

import codecs
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from .conftest import WORKER, Proc, tail, wait_for

pytestmark = pytest.mark.integration

_LINE = re.compile(r'^\d+ +(fsync|rename|renameat2?|write)\((.*)\) += (\d+)$')
_FD = re.compile(r'^\d+<([^>]*)>(?:, "((?:[^"\\]|\\.)*)"(?:\.\.\.)?, \d+)?$')
_QUOTED = re.compile(r'"((?:[^"\\]|\\.)*)"')


def _traced_worker(stack, trace: Path) -> Proc:
    """A solo worker under ``strace`` (its fsync, rename and write calls, written data
    included), one of ``stack.workers``."""
    if shutil.which("strace") is None:
        pytest.skip("strace is not installed")
    if subprocess.run(["strace", "-o", "/dev/null", "true"], capture_output=True).returncode:
        pytest.skip("strace cannot trace here (ptrace not permitted)")
    log = stack.logdir / "worker-traced.log"
    proc = Proc(["strace", "-f", "-qq", "-y", "-s", "262144", "-o", str(trace),
                 "-e", "trace=fsync,rename,renameat,renameat2,write",
                 sys.executable, str(WORKER), "worker", "--pool=solo", "--loglevel=INFO",
                 "-n", "traced@%h", "--without-gossip", "--without-mingle", "--without-heartbeat"],
                stack.env, log)
    stack.workers.append(proc)
    wait_for(lambda: "ready." in tail(log, 400) or not proc.alive(), 120, "the traced worker", [log])
    assert proc.alive(), tail(log)
    return proc


def _events(trace: Path, job_dir: Path) -> list[tuple]:
    """The job's events in order: ("fsync", path), ("publish", path) (a rename into place
    of anything but the record) and ("record", dict) (a rename of ``job.json`` into place,
    with the record it published, from the writes to its temporary)."""
    written: dict[str, list[str]] = {}
    events = []
    record = str(job_dir / "job.json")
    for line in trace.read_text(errors="replace").splitlines():
        found = _LINE.match(line.strip())
        if not found:
            continue
        kind, args, _ = found.groups()
        if kind in ("fsync", "write"):
            fd = _FD.match(args)
            if fd is None or not fd.group(1).startswith(str(job_dir)):
                continue
            if kind == "fsync":
                events.append(("fsync", fd.group(1)))
            elif fd.group(2) is not None and Path(fd.group(1)).name.startswith(".job."):
                written.setdefault(fd.group(1), []).append(fd.group(2))
            continue
        old, new = (codecs.decode(q, "unicode_escape") for q in _QUOTED.findall(args)[:2])
        if not new.startswith(str(job_dir)):
            continue
        if new == record:
            text = codecs.decode("".join(written.pop(old, [])), "unicode_escape")
            events.append(("record", json.loads(text)))
        else:
            events.append(("publish", new))
    return events


def _unflushed_when_done(events: list[tuple], path: str, done) -> list[str]:
    """What is wrong with ``path`` when the first record for which ``done(record)`` holds
    is published: published since its last fsync, or never published."""
    last_publish = last_fsync = None
    for at, (kind, what) in enumerate(events):
        if kind == "publish" and what == path:
            last_publish = at
        elif kind == "fsync" and what == path:
            last_fsync = at
        elif kind == "record" and done(what):
            if last_publish is None:
                return [f"{path}: never published before the record said done"]
            if last_fsync is None or last_fsync < last_publish:
                return [f"{path}: not flushed since its rename when the record said done"]
            return []
    return [f"no record says done for {path}"]


def test_a_view_is_on_the_disk_before_the_record_says_it_done(own_stack, photoset, tmp_path):
    """Each view of the textures fan-out: its file flushed before the first record that
    marks it done (``views[k] == 1.0``, what ``run_stage`` skips on). The view's progress
    callback, told (1, 1) as the view ends, wrote that 1.0 into the record before the task
    flushed the file. Likewise each stage's files before the record says it done (what
    tests/test_durable_writes.py checks of ``flush_to_disk`` alone, here of ``run_stage``)."""
    stack = own_stack()
    trace = tmp_path / "worker.strace"
    _traced_worker(stack, trace)
    stack.start_api()
    job_id = stack.submit(photoset)
    stack.wait_done(job_id, timeout=300)
    job_dir = stack.data_dir / job_id
    events = _events(trace, job_dir)
    views = sorted((job_dir / "textures").glob("view_*.npz"))
    assert views, "no view textures"
    problems = []
    for path in views:
        k = str(int(path.stem.split("_")[1]))
        problems += _unflushed_when_done(
            events, str(path), lambda r, k=k: float(
                (r["stages"]["textures"].get("views") or {}).get(k, 0.0)) >= 1.0)
    # and each stage's own: its record file, and the folder it publishes
    for name, folder in (("calibrate", None), ("matte", None), ("reconstruct", "reconstruct"),
                         ("textures", None), ("pack", "bundle"), ("preview", "preview")):
        for path in [job_dir / "stages" / f"{name}.json"] + ([job_dir / folder] if folder else []):
            problems += _unflushed_when_done(
                events, str(path), lambda r, name=name: r["stages"][name]["state"] in ("done", "skipped"))
    assert problems == []


def test_the_views_the_textures_stage_computes_are_on_the_disk_before_it_is_done(
        own_stack, photoset, tmp_path):
    """The textures stage's gather computes the views whose file is missing (here one
    deleted while the gather waits: lost as a power cut loses a rename), and those files
    must be flushed before the record says textures done; the gather flushed only its
    ``stages/textures.json``."""
    stack = own_stack(TREECORE_IT_STAGE_DELAY="1.5")  # time enough to delete a view
    trace = tmp_path / "worker.strace"
    _traced_worker(stack, trace)
    stack.start_api()
    job_id = stack.submit(photoset)
    job_dir = stack.data_dir / job_id

    def gathering():
        try:
            return json.loads((job_dir / "job.json").read_text())["stages"]["textures"].get("gathering")
        except (OSError, ValueError):
            return None

    wait_for(gathering, 240, "the gather to start", stack.logs, every=0.05)
    lost = job_dir / "textures" / "view_0002.npz"
    lost.unlink()  # the gather sleeps TREECORE_IT_STAGE_DELAY before it looks
    job = stack.wait_done(job_id, timeout=300)
    textures = next(s for s in job["stages"] if s["name"] == "textures")
    assert textures["info"]["views_computed_here"] == 1, textures
    events = _events(trace, job_dir)
    assert _unflushed_when_done(events, str(lost),
                                lambda r: r["stages"]["textures"]["state"] == "done") == []
