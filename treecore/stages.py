"""Pipeline stages: plain functions, a job directory in, files in that job directory out.

The CLI runs them in-process and the Celery worker runs one per task, with the same result.
Each stage reads only what earlier stages wrote and writes its own sub-folder under a
temporary name that is renamed when complete, so a crashed or repeated stage never leaves
a half-written output (stages are idempotent).

Job directory layout::

    job/
      input/          the photo set as given: photos, optional transforms.json or COLMAP model
      calibrate/      transforms.json               (skipped when the input has cameras)
      matte/          <name>.alpha.png <name>.fg.png (skipped when the photos carry alpha)
      reconstruct/    grid.npz, manifest.json, report images
      textures/       view_<k>.npz per input view   (one task per view in the worker)
      bundle/         manifest.json, cells.npz, atlases: the packed tree asset
      preview/        preview.png
"""
from __future__ import annotations

import json
import logging
import os
import shutil
import time
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Iterator, Optional

from .errors import InputError

log = logging.getLogger(__name__)

Progress = Callable[[int, int], None]
"""progress(done, total): called between steps of a long stage; treecore knows nothing else."""

STAGES = ("calibrate", "matte", "reconstruct", "textures", "pack", "preview")


@dataclass
class StageResult:
    """What a stage did: ``skipped`` with a ``reason``, or its wall time and figures."""

    name: str
    skipped: bool = False
    reason: str = ""
    seconds: float = 0.0
    info: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        return asdict(self)


def _noop(done: int, total: int) -> None:
    return None


@contextmanager
def atomic_dir(final: Path) -> Iterator[Path]:
    """Yield a fresh temporary folder beside ``final``; on success it replaces ``final``."""
    final = Path(final)
    tmp = final.with_name(f".{final.name}.tmp{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    old = final.with_name(f".{final.name}.old{os.getpid()}")
    if final.exists():
        os.replace(final, old)
    os.replace(tmp, final)
    shutil.rmtree(old, ignore_errors=True)


def write_json(path: Path, data) -> None:
    """Write JSON atomically."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_text(json.dumps(data, indent=2, default=_json_default))
    os.replace(tmp, path)


def _json_default(obj):
    import numpy as np

    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


# --------------------------------------------------------------------------- the contract
# The worker and the CLI use only these entry points.

def run(name: str, job_dir: Path, params, progress: Optional[Progress] = None) -> StageResult:
    """Run stage ``name`` (one of STAGES) on ``job_dir`` with ``PipelineParams``.

    A stage the job does not need returns ``StageResult(skipped=True, reason=...)``.
    Raises InputError for bad input (no retry makes sense), TreecoreError subclasses otherwise.
    """
    if name not in STAGES:
        raise InputError(f"unknown stage {name!r}; one of {', '.join(STAGES)}")
    job_dir = Path(job_dir)
    start = time.perf_counter()
    result = _STAGE_FUNCTIONS[name](job_dir, params, progress or _noop)
    result.seconds = round(time.perf_counter() - start, 4)
    log.info("stage %s of %s: %s in %.2f s", name, job_dir, "skipped" if result.skipped else "done",
             result.seconds)
    return result


_STAGE_FUNCTIONS: dict[str, Callable[[Path, object, Progress], StageResult]] = {}
