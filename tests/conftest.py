from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = ROOT.parent / "shared" / "data"


def shared_data(name: str) -> Path:
    """A third-party data set from ../shared/data, or skip the test with the reason."""
    path = SHARED_DATA / name
    if not path.exists():
        pytest.skip(f"third-party data {path} is absent (it lives beside the checkout, not in it)")
    return path


def folder_bytes(root: Path) -> dict:
    """Every file under ``root``: {path relative to it (posix): its bytes}."""
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file()}


def work_left_by_a_stopped_process(target: Path, kind: str = "work") -> Path:
    """A ``treecore.paths.work_dir`` folder beside ``target`` whose process has exited without
    deleting it (as a killed run leaves it): made by a child process."""
    import subprocess
    import sys

    code = ("import sys; from treecore.paths import work_dir\n"
            "with work_dir(sys.argv[1], sys.argv[2], keep=True) as folder: print(folder)")
    out = subprocess.run([sys.executable, "-c", code, str(target), kind], check=True,
                         capture_output=True, text=True).stdout
    return Path(out.strip())


@pytest.fixture(scope="session")
def lego():
    return shared_data("lego-25")


@pytest.fixture(scope="session")
def fox():
    return shared_data("fox")


@pytest.fixture(scope="session")
def tree128(tmp_path_factory) -> Path:
    """The synthetic sparse tree (seed 1), 18 training and 3 held-out views at 128 px, as a
    nerf_synthetic photo set: the end-to-end tests' scene."""
    from treecore.synthetic import write_photoset

    return write_photoset(tmp_path_factory.mktemp("syn") / "tree", style="sparse", seed=1,
                          n_train=18, n_test=3, width=128, height=128)


@pytest.fixture(scope="session")
def tiny_bundle_dir(tmp_path_factory) -> Path:
    """A synthetic tree through the whole pipeline (8 views at 96 px, level 3): a bundle
    folder for tests that only read it (copy it before changing it)."""
    from treecore.cli import run_pipeline
    from treecore.params import PipelineParams, parse_params
    from treecore.synthetic import write_photoset

    base = tmp_path_factory.mktemp("tiny_bundle")
    photos = write_photoset(base / "photos", n_train=8, n_test=0, width=96, height=96, samples=1)
    run_pipeline(photos, base / "bundle", parse_params({"reconstruct": {"grid": {"level": 3}}},
                                                       PipelineParams), quiet=True)
    return base / "bundle"


@pytest.fixture
def small_disk(tmp_path) -> Path:
    """A 24 MB tmpfs, unmounted afterwards (skipped where this process may not mount one)."""
    import subprocess

    mount = tmp_path / "small"
    mount.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=24m", "tmpfs", str(mount)],
                          capture_output=True, text=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.strip()}")
    yield mount
    subprocess.run(["umount", "-l", str(mount)], check=False)


def fill_disk(disk: Path) -> Path:
    """Write a file until ``disk`` has no space left; returns it (remove it to free the space)."""
    filler = disk / "filler"
    with open(filler, "wb") as f:
        try:
            while True:
                f.write(b"\0" * 65536)
                f.flush()
        except OSError:
            pass
    return filler
