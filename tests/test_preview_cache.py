"""The API's caches (previews, GLB variants) keep the newest files of a job, a bounded number."""
import os

from service.files import evict_oldest


def test_only_the_newest_previews_are_kept_and_half_written_ones_are_left(tmp_path):
    names = [f"az{k}_el0_dauto_64x64_guide0.5.png" for k in range(5)]
    for k, name in enumerate(names):
        (tmp_path / name).write_bytes(b"png")
        os.utime(tmp_path / name, ns=(10**18 + k * 10**9,) * 2)  # one second apart, oldest first
    (tmp_path / ".az9.tmp-host-1-abcdef12.png").write_bytes(b"half")  # a render being written
    assert sorted(p.name for p in evict_oldest(tmp_path, ".png", keep=3)) == names[:2]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(names[2:] + [".az9.tmp-host-1-abcdef12.png"])
    assert evict_oldest(tmp_path, ".png", keep=3) == []
