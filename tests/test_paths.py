"""treecore.paths: what every writer relies on. A write that fails leaves the old file or
folder as it was and no temporary name behind; one that succeeds leaves only the new one."""
import shutil
import socket
from pathlib import Path

import numpy as np
import pytest

from treecore.billboard import ViewTextures
from treecore.errors import InputError
from treecore.imageio import read_image, write_image
from treecore.jsonio import write_json
from tests.conftest import work_left_by_a_stopped_process
from treecore.paths import (atomic_dir, atomic_file, remove, remove_dead_temps, remove_stale_work, replace_dir,
                            temp_sibling, temp_siblings, work_dir)


def test_atomic_file_replaces_on_success_and_keeps_the_old_file_on_failure(tmp_path):
    path = tmp_path / "a.json"
    path.write_text("old")
    with atomic_file(path) as tmp:
        assert tmp.parent == tmp_path and tmp.suffix == ".json" and tmp.name.startswith(".a.")
        tmp.write_text("new")
        assert path.read_text() == "old"            # nothing shows before the body returns
    assert path.read_text() == "new"
    with pytest.raises(RuntimeError):
        with atomic_file(path) as tmp:
            tmp.write_text("half")
            raise RuntimeError("the writer failed midway")
    assert path.read_text() == "new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json"]


def test_atomic_dir_and_replace_dir_swap_whole_folders(tmp_path):
    final = tmp_path / "bundle"
    with atomic_dir(final) as tmp:
        (tmp / "x").write_text("1")
    assert [p.name for p in final.iterdir()] == ["x"]
    with pytest.raises(KeyboardInterrupt):
        with atomic_dir(final) as tmp:
            (tmp / "y").write_text("2")
            raise KeyboardInterrupt
    assert [p.name for p in final.iterdir()] == ["x"]
    src = tmp_path / "src"
    src.mkdir()
    (src / "z").write_text("3")
    replace_dir(src, final)
    assert [p.name for p in final.iterdir()] == ["z"] and not src.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bundle"]


def test_replace_dir_replaces_a_file_or_a_link_and_leaves_nothing_aside(tmp_path):
    for make in (lambda f: f.write_text("a file"), lambda f: f.symlink_to(tmp_path / "elsewhere")):
        final = tmp_path / "out"
        make(final)
        src = tmp_path / "src"
        src.mkdir()
        (src / "x").write_text("1")
        replace_dir(src, final)
        assert final.is_dir() and not final.is_symlink() and [p.name for p in final.iterdir()] == ["x"]
        assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
        shutil.rmtree(final)


def test_view_textures_save_writes_the_name_given(tmp_path):
    vt = ViewTextures(np.zeros((2, 4, 4, 4), np.uint8), np.array([True, False]), {"k": 1})
    for name in ("view_0.npz", "view.0001", "textures.bin"):
        written = vt.save(tmp_path / name)
        assert written == tmp_path / name
        back = ViewTextures.load(written)
        np.testing.assert_array_equal(back.valid, vt.valid)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["textures.bin", "view.0001", "view_0.npz"]


def test_writers_that_fail_leave_the_old_file_and_no_temporary(tmp_path):
    image = tmp_path / "photo.png"
    write_image(image, np.full((4, 4, 3), 0.5, np.float32))
    before = read_image(image)
    with pytest.raises(InputError, match=r"photo\.xyz: no image writer") as err:
        write_image(tmp_path / "photo.xyz", np.zeros((4, 4, 3), np.float32))
    assert ".tmp-" not in str(err.value)             # the temporary name never shows
    with pytest.raises(InputError, match="could not write image"):
        write_image(tmp_path / "photo.jpg", np.zeros((70000, 1, 3), np.uint8))  # over JPEG's limit
    with pytest.raises(TypeError):
        write_json(tmp_path / "m.json", {"bad": object()})
    np.testing.assert_array_equal(read_image(image), before)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["photo.png"]



_HOLDER = """
import sys, time
from treecore.paths import work_dir
with work_dir(sys.argv[1]) as folder:
    print(folder, flush=True)
    time.sleep(600)
"""


def test_a_killed_process_work_folder_is_deleted_and_a_live_one_kept(tmp_path):
    """A real process holds a work folder; the sweep leaves it while that process runs and
    deletes it once the process is killed (SIGKILL: no clean-up of its own)."""
    import subprocess
    import sys

    target = tmp_path / "tree.v2"
    holder = subprocess.Popen([sys.executable, "-c", _HOLDER, str(target)], stdout=subprocess.PIPE, text=True)
    try:
        folder = Path(holder.stdout.readline().strip())
        assert folder.parent == tmp_path and (folder / ".lock").is_file()
        assert remove_stale_work(target) == [] and folder.is_dir()
    finally:
        holder.kill()
        holder.wait()
    assert folder.is_dir()  # killed: nothing deleted it
    assert remove_stale_work(target) == [folder] and not folder.exists()


def test_remove_stale_work_takes_only_unlocked_work_folders_of_this_host_and_target(tmp_path, monkeypatch):
    import socket

    target = tmp_path / "tree"
    stale = work_left_by_a_stopped_process(target)
    (stale / "sub").mkdir()
    kept = work_left_by_a_stopped_process(target, "kept")           # --keep-work's
    other = work_left_by_a_stopped_process(tmp_path / "trees")      # another target's
    elsewhere = tmp_path / stale.name.replace(socket.gethostname(), "elsewhere")
    shutil.copytree(work_left_by_a_stopped_process(tmp_path / "x"), elsewhere)  # another host's
    host = socket.gethostname()
    unlocked = tmp_path / f".tree.work-{host}-1-0123abcd"         # no .lock: no locks there
    unlocked.mkdir()
    users = tmp_path / "users"                                     # a link to a user's folder
    users.mkdir()
    (users / ".lock").write_text("")
    link = tmp_path / f".tree.work-{host}-1-abcdef01"
    link.symlink_to(users, target_is_directory=True)
    with work_dir(target, keep=True) as mine:                      # this process's, lock let go
        pass
    deleted = []
    real_rmtree = shutil.rmtree
    monkeypatch.setattr(shutil, "rmtree", lambda path, **kw: (deleted.append(Path(path)), real_rmtree(path, **kw)))
    with work_dir(target) as live:                                 # this process's, in use
        assert remove_stale_work(target) == [stale]
        assert all(p.is_dir() for p in (kept, other, elsewhere, unlocked, users, mine, live))
    assert link not in deleted and not live.exists()  # rmtree never handed the link
    assert remove_stale_work(tmp_path / "missing" / "tree") == []


def test_a_run_clears_the_work_folder_a_killed_run_left(tmp_path):
    from treecore.cli import run_pipeline
    from treecore.errors import InputError
    from treecore.params import PipelineParams

    left = work_left_by_a_stopped_process(tmp_path / "bundle")
    (left / "reconstruct").mkdir()
    photos = tmp_path / "photos"
    photos.mkdir()
    with pytest.raises(InputError):  # an empty folder: the run stops at once, after the clean-up
        run_pipeline(photos, tmp_path / "bundle", PipelineParams(), quiet=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["photos"]


_WRITER = """
import sys, time
from pathlib import Path
from treecore.paths import atomic_dir, atomic_file
with (atomic_dir if sys.argv[2] == "dir" else atomic_file)(Path(sys.argv[1])) as tmp:
    (tmp / "half.bin" if sys.argv[2] == "dir" else tmp).write_bytes(b"half")
    print(tmp, flush=True)
    time.sleep(600)
"""


class _Writer:
    """A real process in the midst of writing ``path`` (``atomic_file``, or ``atomic_dir``
    when ``kind`` is "dir"); ``tmp`` is the temporary it writes."""

    def __init__(self, path: Path, kind: str = "file"):
        import subprocess
        import sys

        self.process = subprocess.Popen([sys.executable, "-c", _WRITER, str(path), kind],
                                        stdout=subprocess.PIPE, text=True)
        self.tmp = Path(self.process.stdout.readline().strip())
        assert self.tmp.parent == path.parent and self.tmp.exists()

    def kill(self) -> Path:
        """SIGKILL: it cleans up nothing; returns the temporary it left."""
        self.process.kill()
        self.process.wait()
        self.process.stdout.close()
        return self.tmp


def _dead_pid() -> int:
    """The pid of a process of this host that has exited."""
    import subprocess
    import sys

    return int(subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                              check=True, capture_output=True, text=True).stdout)


def test_the_next_write_of_a_file_deletes_what_killed_writers_of_it_left_and_nothing_live(tmp_path):
    glb = tmp_path / "tree.glb"
    live, killed = _Writer(glb), _Writer(glb)
    try:
        left = killed.kill()
        host = socket.gethostname()
        others = [tmp_path / f".tree.tmp-elsewhere-{_dead_pid()}-0123abcd.glb",   # another host's
                  tmp_path / f".trees.tmp-{host}-{_dead_pid()}-0123abcd.glb",     # another path's
                  tmp_path / f".tree.tmp-{host}-{_dead_pid()}-0123abcd.gltf"]     # another path's
        for path in others:
            path.write_bytes(b"")
        with atomic_file(glb) as tmp:
            assert not left.exists() and live.tmp.read_bytes() == b"half"
            tmp.write_bytes(b"whole")
        assert glb.read_bytes() == b"whole" and live.tmp.exists() and all(p.exists() for p in others)
        assert remove_dead_temps([glb]) == []  # the live writer's stays
    finally:
        live_left = live.kill()
    assert remove_dead_temps([glb]) == [live_left]
    assert sorted(tmp_path.iterdir()) == sorted([glb, *others])


def test_a_folder_write_or_a_run_deletes_the_folders_killed_writers_left_beside_it(tmp_path):
    from treecore.cli import run_pipeline
    from treecore.errors import InputError
    from treecore.params import PipelineParams

    bundle = tmp_path / "bundle"
    bundle.mkdir()
    host = socket.gethostname()
    left = [_Writer(bundle, "dir").kill(),                                    # atomic_dir's
            tmp_path / f".bundle.old-{host}-{_dead_pid()}-0123abcd",         # replace_dir's old one,
            tmp_path / f".bundle.new-{host}-{_dead_pid()}-4567cdef"]         # the new one in; work_dir's
    for path in left[1:]:
        (path / "textures").mkdir(parents=True)
    kept = work_left_by_a_stopped_process(bundle, "kept")                     # --keep-work's: kept
    with atomic_dir(bundle) as tmp:
        assert not any(p.exists() for p in left)
        (tmp / "manifest.json").write_text("{}")
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["bundle", kept.name])
    shutil.rmtree(bundle)  # (a run will not replace a folder that is not a bundle)
    left = tmp_path / f".bundle.tmp-{host}-{_dead_pid()}-89abcdef"
    left.mkdir()
    photos = tmp_path / "photos"
    photos.mkdir()
    with pytest.raises(InputError):  # an empty folder: the run stops at once, after the clean-up
        run_pipeline(photos, bundle, PipelineParams(), quiet=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([kept.name, "photos"])


_SET_ASIDE_AND_KILLED = """
import os, signal, sys
from pathlib import Path
from treecore.paths import replace_dir
first_replace = os.replace
def replace_then_die(src, dst):
    first_replace(src, dst)
    os.kill(os.getpid(), signal.SIGKILL)  # between replace_dir's two renames
os.replace = replace_then_die
replace_dir(Path(sys.argv[1]), Path(sys.argv[2]))
"""


def test_a_replace_killed_between_its_renames_leaves_the_last_version_standing(tmp_path):
    """``replace_dir`` sets the old folder aside, then moves the new one in: a process killed
    between the two leaves no folder under the name. The next writer of the name renames the
    old one back before it writes, so a run that then fails leaves the last whole bundle."""
    import subprocess
    import sys

    from treecore.cli import run_pipeline
    from treecore.errors import InputError
    from treecore.params import PipelineParams

    bundle, new = tmp_path / "bundle", tmp_path / "new"
    for folder, text in ((bundle, "the last whole one"), (new, "half published")):
        folder.mkdir()
        (folder / "manifest.json").write_text(text)
    died = subprocess.run([sys.executable, "-c", _SET_ASIDE_AND_KILLED, str(new), str(bundle)])
    assert died.returncode == -9 and not bundle.exists()
    assert [p.name.split("-")[0] for p in tmp_path.iterdir() if p.name != "new"] == [".bundle.old"]
    photos = tmp_path / "photos"
    photos.mkdir()
    with pytest.raises(InputError):  # a run into it that fails at once
        run_pipeline(photos, bundle, PipelineParams(), quiet=True)
    assert (bundle / "manifest.json").read_text() == "the last whole one"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bundle", "new", "photos"]
    with atomic_dir(bundle) as tmp:  # the next write replaces it as usual
        (tmp / "manifest.json").write_text("the next one")
    assert (bundle / "manifest.json").read_text() == "the next one"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bundle", "new", "photos"]
    subprocess.run([sys.executable, "-c", _SET_ASIDE_AND_KILLED, str(new), str(bundle)])
    (tmp_path / "third").mkdir()
    replace_dir(tmp_path / "third", bundle)  # as calibrate replaces sparse/0: no folder write first
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bundle", "new", "photos"]


def test_a_kept_work_folder_survives_the_next_run(tmp_path, capsys):
    from treecore.cli import run_pipeline
    from treecore.errors import InputError
    from treecore.params import PipelineParams

    photos = tmp_path / "photos"
    photos.mkdir()
    with pytest.raises(InputError):
        run_pipeline(photos, tmp_path / "bundle", PipelineParams(), quiet=True, keep_work=True)
    kept = capsys.readouterr().err.split("work directory kept: ")[1].strip()
    assert (tmp_path / kept).parent == tmp_path and (tmp_path / kept / "input").is_symlink()
    with pytest.raises(InputError):
        run_pipeline(photos, tmp_path / "bundle", PipelineParams(), quiet=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["photos", (tmp_path / kept).name])


def test_temp_siblings_names_what_the_writers_of_that_path_leave_and_nothing_else(tmp_path):
    bundle, manifest = tmp_path / "bundle", tmp_path / "manifest.json"
    host = socket.gethostname()
    theirs = [temp_sibling(bundle), temp_sibling(bundle, "old"), temp_sibling(manifest),
              tmp_path / f".bundle.tmp-{host}-17-0123abcd"]  # any process of this host
    not_theirs = [bundle, manifest, temp_sibling(bundle, "work"), temp_sibling(tmp_path / "bundle2"),
                  temp_sibling(tmp_path / "manifest.txt"), tmp_path / f".bundle.tmp-{host}-17-0123abcd.old",
                  tmp_path / ".bundle.tmp-other-host-17-0123abcd", tmp_path / ".bundle.tmp-notes",
                  tmp_path / f".bundle.tmp-{host}-x-0123abcd"]
    for path in theirs + not_theirs:
        path.write_bytes(b"")
    assert temp_siblings(bundle) == sorted(theirs[:2] + theirs[3:])
    assert temp_siblings(manifest) == [theirs[2]]
    assert temp_siblings(tmp_path / "missing" / "bundle") == []


def test_remove_deletes_a_folder_a_file_or_a_link_but_never_what_a_link_points_to(tmp_path):
    target = tmp_path / "target"
    target.mkdir()
    (target / "keep.txt").write_text("kept")
    folder, file, link = tmp_path / "folder", tmp_path / "file.txt", tmp_path / "link"
    (folder / "sub").mkdir(parents=True)
    (folder / "sub" / "a.txt").write_text("a")
    file.write_text("f")
    link.symlink_to(target)
    assert all(remove(p) for p in (folder, file, link)) and not remove(tmp_path / "never-was")
    assert not folder.exists() and not file.exists() and not link.is_symlink()
    assert (target / "keep.txt").read_text() == "kept"
