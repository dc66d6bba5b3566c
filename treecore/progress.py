"""Progress callbacks: what a long stage tells the command line and the service.

A stage calls ``progress(done, total)`` between its steps; the command line prints it, the
worker writes ``done / total`` into the job record and stops a cancelled job there.
"""
from __future__ import annotations

from typing import Callable, Optional

Progress = Callable[[int, int], None]
"""progress(done, total): called between steps of a long stage; treecore knows nothing else."""


class Phases:
    """One rising count, out of ``scale``, over a stage made of phases of known relative cost.

    Each phase reports its own ``(done, total)`` through ``part(name)``; this maps it to the
    share of the stage that the phase's weight gives (weights are relative: shares of the
    stage's time as measured), so the caller sees one total and a count that never goes down.
    ``finish(name)`` ends a phase that has no steps or stops early (a solve that converged);
    ``finish()`` ends the stage. A report that does not raise the count is not passed on (a
    log would repeat its line). With ``progress`` None every call does nothing.

    >>> seen = []
    >>> phases = Phases(lambda d, t: seen.append((d, t)), {"trace": 1, "fit": 3})
    >>> phases.part("trace")(1, 2); phases.finish("trace"); phases.part("fit")(1, 3); phases.finish()
    >>> seen
    [(12, 100), (25, 100), (50, 100), (100, 100)]
    """

    def __init__(self, progress: Optional[Progress], weights: dict[str, float], scale: int = 100):
        if not weights or min(weights.values()) < 0 or sum(weights.values()) <= 0:
            raise ValueError(f"phase weights must be >= 0 with a positive sum, got {weights}")
        total = float(sum(weights.values()))
        self._progress, self._scale, self._count = progress, scale, 0
        self._span: dict[str, tuple[float, float]] = {}
        start = 0.0
        for name, weight in weights.items():
            self._span[name] = (start, weight / total)
            start += weight / total

    def part(self, name: str) -> Optional[Progress]:
        """The callback of phase ``name`` (None when there is nothing to report to)."""
        if self._progress is None:
            return None
        self._span[name]  # a KeyError here names a phase the weights left out
        return lambda done, total: self._report(name, done / total if total > 0 else 1.0)

    def finish(self, name: Optional[str] = None) -> None:
        """Phase ``name`` done; with no name, the whole stage."""
        if name is None:
            self._emit(self._scale)
        else:
            self._report(name, 1.0)

    def _report(self, name: str, fraction: float) -> None:
        start, share = self._span[name]
        self._emit(int(self._scale * (start + share * min(max(fraction, 0.0), 1.0)) + 1e-9))

    def _emit(self, count: int) -> None:
        count = min(count, self._scale)
        if self._progress is None or count <= self._count:
            return
        self._count = count
        self._progress(count, self._scale)
