"""What must survive a power cut is on the disk before it is published: the system calls
themselves, traced with strace, of an upload accepted, a job record updated and a stage's
outputs flushed (a rename alone may reach the disk before the data it names: after a crash,
a job "done" with empty files, or a 202 for photos that are gone)."""
from __future__ import annotations

import re
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

_CALL = re.compile(r'^(?:\d+ +)?(fsync|rename|renameat2?)\((.*)\) += 0$')
_FD_PATH = re.compile(r"^\d+<(.*)>$")
_QUOTED = re.compile(r'"((?:[^"\\]|\\.)*)"')


def _traced(tmp_path: Path, code: str) -> list[tuple[str, tuple[str, ...]]]:
    """Run ``code`` in a Python child under strace; its successful fsync and rename calls in
    order, as ("fsync", (path,)) and ("rename", (old, new))."""
    if shutil.which("strace") is None:
        pytest.skip("strace is not installed")
    if subprocess.run(["strace", "-o", "/dev/null", "true"], capture_output=True).returncode:
        pytest.skip("strace cannot trace here (ptrace not permitted)")
    log = tmp_path / "strace.log"
    done = subprocess.run(
        ["strace", "-f", "-qq", "-y", "-s", "4096", "-e", "trace=fsync,rename,renameat,renameat2",
         "-o", str(log), sys.executable, "-c", textwrap.dedent(code)],
        cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    calls = []
    for line in log.read_text().splitlines():
        found = _CALL.match(line.strip())
        if not found:
            continue
        kind, args = found.groups()
        if kind == "fsync":
            calls.append(("fsync", (_FD_PATH.match(args).group(1),)))
        else:
            calls.append(("rename", tuple(_QUOTED.findall(args)[:2])))
    return calls


def _index(calls, call) -> int:
    assert call in calls, f"{call} not among {calls}"
    return calls.index(call)


def test_an_accepted_upload_is_on_the_disk_before_its_folder_is_published(tmp_path):
    jobs = tmp_path / "jobs"
    calls = _traced(tmp_path, f"""
        from pathlib import Path
        from service.uploads import Incoming, accept
        from tests.integration.conftest import make_photoset
        from worker.jobs import JobStore
        from worker.settings import Settings

        photos = make_photoset(Path({str(tmp_path / 'set')!r}), n=4, size=32)
        settings = Settings(data_dir={str(jobs)!r}, redis_url="redis://127.0.0.1:1/0")
        files = [open(p, "rb") for p in sorted((photos / "train").glob("*.png"))]
        accept([Incoming(f.name.rsplit("/", 1)[-1], f) for f in files],
               Incoming("transforms_train.json", open(photos / "transforms_train.json", "rb")),
               None, settings, JobStore(settings))
    """)
    (job,) = [p for p in jobs.iterdir() if not p.name.startswith(".")]
    published = [c for c in calls if c[0] == "rename" and c[1][1] == str(job)]
    assert len(published) == 1, calls
    at = calls.index(published[0])
    staged = Path(published[0][1][0])
    synced = {c[1][0] for c in calls[:at] if c[0] == "fsync"}
    wanted = {str(staged / p.relative_to(job)) for p in job.rglob("*")} | {str(staged)}
    assert wanted - synced == set(), "published before these were on the disk"
    assert ("fsync", (str(jobs),)) in calls[at + 1:]  # and the rename itself


def test_a_job_record_is_on_the_disk_before_and_after_its_rename(tmp_path):
    jobs = tmp_path / "jobs"
    calls = _traced(tmp_path, f"""
        from pathlib import Path
        from worker.jobs import JobStore, new_record
        from worker.settings import Settings

        settings = Settings(data_dir={str(jobs)!r}, redis_url="redis://127.0.0.1:1/0")
        store = JobStore(settings)
        folder = Path({str(jobs)!r}) / ("0" * 32)
        folder.mkdir(parents=True)
        store.write_initial(folder, new_record("0" * 32, {{}}, {{}}))
        store.update("0" * 32, lambda r: r.update(state="running"))
    """)
    record = str(jobs / ("0" * 32) / "job.json")
    writes = [c for c in calls if c[0] == "rename" and c[1][1] == record]
    assert len(writes) == 2, calls
    for write in writes:
        at = calls.index(write)
        assert calls[at - 1] == ("fsync", (write[1][0],))  # the new content, under its temporary name
        assert calls[at + 1] == ("fsync", (str(jobs / ("0" * 32)),))  # the rename


def test_a_stage_s_outputs_are_flushed_before_it_is_recorded_done(tmp_path):
    """``worker.tasks.flush_to_disk``, which a stage's task calls before the record says
    done: every file and folder of what the stage published, then the folder holding it."""
    job = tmp_path / "job"
    for rel in ("bundle/manifest.json", "bundle/atlas/rgb_0.png", "bundle/atlas/alpha_0.png",
                "stages/pack.json"):
        (job / rel).parent.mkdir(parents=True, exist_ok=True)
        (job / rel).write_text(rel)
    calls = _traced(tmp_path, f"""
        from pathlib import Path
        from worker.tasks import flush_to_disk

        job = Path({str(job)!r})
        flush_to_disk([job / "bundle", job / "stages" / "pack.json", job / "not-published"])
    """)
    synced = [c[1][0] for c in calls if c[0] == "fsync"]
    wanted = [str(p) for p in job.rglob("*")] + [str(job)]
    assert sorted(set(synced)) == sorted(wanted)
    assert synced.index(str(job)) > synced.index(str(job / "bundle" / "manifest.json"))
