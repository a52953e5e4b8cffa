import os

import pytest

from iimdepth.io.atomic import atomic_path, write_text_atomic


def test_success_renames_and_leaves_no_temporary(tmp_path):
    p = write_text_atomic(tmp_path / "sub" / "a.txt", "hello")
    assert p.read_text() == "hello"
    assert [f.name for f in p.parent.iterdir()] == ["a.txt"]


def test_failure_leaves_nothing(tmp_path):
    with pytest.raises(RuntimeError):
        with atomic_path(tmp_path / "a.txt") as tmp:
            tmp.write_text("half")
            raise RuntimeError("interrupted")
    assert list(tmp_path.iterdir()) == []


def test_failure_keeps_the_previous_complete_file(tmp_path):
    write_text_atomic(tmp_path / "a.txt", "old")
    with pytest.raises(RuntimeError):
        with atomic_path(tmp_path / "a.txt") as tmp:
            tmp.write_text("new but incomplete")
            raise RuntimeError
    assert (tmp_path / "a.txt").read_text() == "old"


def test_mode_follows_umask_not_mkstemp(tmp_path):
    old = os.umask(0o022)
    try:
        p = write_text_atomic(tmp_path / "a.txt", "x")
    finally:
        os.umask(old)
    assert p.stat().st_mode & 0o777 == 0o644


def test_temporary_keeps_the_suffix(tmp_path):
    with atomic_path(tmp_path / "img.png") as tmp:
        assert tmp.suffix == ".png" and tmp.parent == tmp_path
        tmp.write_bytes(b"")


def test_a_claim_refuses_a_second_live_writer_and_is_released(tmp_path):
    import subprocess
    import sys

    import pytest

    from iimdepth.errors import InputError
    from iimdepth.io.atomic import Claim, clean_stale_parts, other_writers

    target = tmp_path / "deep" / "out"
    claim = Claim(target)
    assert claim.path.parent == target.parent and other_writers(target) == []  # its own PID is not "other"
    claim.release()
    assert not (tmp_path / "deep").exists()  # the folder it made for the claim, empty, is gone again
    # another live process holding a temporary of the same target: refused, naming it
    other = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        target.parent.mkdir(parents=True)
        (target.parent / f".out.{other.pid}-abcdefgh.part").mkdir()
        with pytest.raises(InputError, match=f"another process \\(PID {other.pid}\\) is writing"):
            Claim(target)
        assert [p.name for p in target.parent.iterdir()] == [f".out.{other.pid}-abcdefgh.part"]
    finally:
        other.kill()
        other.wait()
    # once it is gone its temporary is stale: removed, and the claim goes through
    assert clean_stale_parts(target) == 1
    Claim(target).release()
