"""Atomic writes: whole or nothing, permissions as the umask says, a secret made once."""

from __future__ import annotations

import os
import stat
import threading

import pytest

from pipeline.io.atomic import atomic_dir, atomic_file, read_or_create_secret, umask, write_text_atomic


@pytest.fixture
def umask_022():
    old = os.umask(0o022)
    yield
    os.umask(old)


def _mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


def test_umask_is_read_without_changing_it(umask_022):
    assert umask() == 0o022
    assert umask() == 0o022 and os.umask(0o022) == 0o022


def test_files_and_folders_get_the_umask_s_permissions(tmp_path, umask_022):
    assert _mode(write_text_atomic(tmp_path / "a.json", "{}")) == 0o644
    with atomic_dir(tmp_path / "out") as d:
        (d / "x").write_text("x")
    assert _mode(tmp_path / "out") == 0o755 and (tmp_path / "out" / "x").read_text() == "x"
    os.umask(0o077)
    assert _mode(write_text_atomic(tmp_path / "b.json", "{}")) == 0o600


def test_an_error_leaves_nothing_behind_and_the_old_file_whole(tmp_path):
    write_text_atomic(tmp_path / "a.txt", "old")
    with pytest.raises(RuntimeError), atomic_file(tmp_path / "a.txt") as tmp:
        tmp.write_text("half")
        raise RuntimeError("interrupted")
    with pytest.raises(RuntimeError), atomic_dir(tmp_path / "d") as d:
        (d / "f").write_text("half")
        raise RuntimeError("interrupted")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt"]
    assert (tmp_path / "a.txt").read_text() == "old"


def test_a_folder_replaces_the_one_before(tmp_path):
    for text in ("first", "second"):
        with atomic_dir(tmp_path / "d") as d:
            (d / text).write_text(text)
    assert [p.name for p in (tmp_path / "d").iterdir()] == ["second"]
    assert [p.name for p in tmp_path.iterdir()] == ["d"]


def test_a_secret_is_made_once_owner_only_and_agreed_by_racing_starts(tmp_path, umask_022):
    path = tmp_path / "secret-key"
    seen, made = [], []
    barrier = threading.Barrier(8)

    def start(i: int) -> None:
        barrier.wait()
        seen.append(read_or_create_secret(path, lambda: made.append(i) or f"key-{i}"))

    threads = [threading.Thread(target=start, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(set(seen)) == 1 and seen[0].startswith("key-")
    assert _mode(path) == 0o600
    assert read_or_create_secret(path, lambda: "other") == seen[0]
    assert [p.name for p in tmp_path.iterdir()] == ["secret-key"]
