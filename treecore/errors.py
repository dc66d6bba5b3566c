"""One exception hierarchy for treecore.

Every exception keeps its message as its only positional argument so that it survives
pickling across a Celery worker (``Exception.__init__(self, message)``).
"""
from __future__ import annotations

import zipfile
import zlib


class TreecoreError(Exception):
    """Root of all treecore errors. ``code`` is a stable machine-readable name."""

    code = "treecore_error"

    def __init__(self, message: str):
        super().__init__(message)
        self.message = message

    def __str__(self) -> str:
        return self.message


class InputError(TreecoreError, ValueError):
    """Malformed photos, cameras, arrays or parameters."""

    code = "bad_input"


class EmptyHullError(InputError):
    """The alpha masks' visual hull is empty: the views disagree on where the tree is (bad
    cameras, or mattes that took the background for the tree or the tree for background)."""


class CalibrationError(TreecoreError):
    """Structure from motion could not register enough views."""

    code = "calibration_failed"


class ConvergenceError(TreecoreError):
    """An iterative solver stopped above its tolerance."""

    code = "not_converged"


DAMAGED_NPZ = (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile, zlib.error)
"""What ``np.load`` of a damaged or cut .npz raises, and reading its arrays or a missing one:
the readers of bundle files turn these into an InputError naming the file."""


def one_line(message: str) -> str:
    """A library's message (OpenImageIO's, pycolmap's: often several lines) on one line for
    ours: its lines stripped, repeats dropped, joined by '; '."""
    lines = [line.strip() for line in (message or "").splitlines() if line.strip()]
    return "; ".join(dict.fromkeys(lines))
