"""torchrig.safepath: paths inside a folder someone else may have made (links, sizes, non-files, terminal text)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from torchrig.errors import RunError, TorchrigError
from torchrig.safepath import (
    UnsafePathError,
    find_link,
    inside,
    open_nofollow,
    printable,
    printable_lines,
    read_json,
    read_text,
    refuse_links,
)


def _tree(root: Path) -> Path:
    (root / "a" / "b").mkdir(parents=True)
    (root / "a" / "b" / "f.txt").write_text("x")
    (root / "g.txt").write_text("y")
    return root


def test_the_error_is_a_torchrig_error_and_a_value_error():
    assert issubclass(UnsafePathError, TorchrigError) and issubclass(UnsafePathError, ValueError)


def test_find_link_finds_none_in_a_plain_tree(tmp_path):
    assert find_link(_tree(tmp_path / "run")) is None
    refuse_links(tmp_path / "run")  # no error


def test_find_link_finds_a_nested_link_to_a_file_or_a_folder_without_following_it(tmp_path):
    run = _tree(tmp_path / "run")
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "deeper").mkdir()
    os.symlink(outside, run / "a" / "b" / "zz")
    assert find_link(run) == run / "a" / "b" / "zz"
    (run / "a" / "b" / "zz").unlink()
    os.symlink(tmp_path / "missing", run / "a" / "dangling")  # a dangling link is a link too
    assert find_link(run) == run / "a" / "dangling"


def test_find_link_excludes_the_root_the_caller_named(tmp_path):
    run = _tree(tmp_path / "run")
    os.symlink(run, tmp_path / "alias")
    assert find_link(tmp_path / "alias") is None


def test_refuse_links_names_the_link_and_raises_the_callers_error(tmp_path):
    run = _tree(tmp_path / "run")
    os.symlink("/etc/passwd", run / "g2.txt")
    with pytest.raises(UnsafePathError, match="a symbolic link inside the run directory") as e:
        refuse_links(run)
    assert str(run / "g2.txt") in str(e.value)
    with pytest.raises(RunError, match="inside the asset folder"):
        refuse_links(run, what="asset folder", error=RunError)


def test_inside_keeps_a_path_in_its_folder(tmp_path):
    folder = _tree(tmp_path / "asset")
    assert inside(folder, "a/b/f.txt", "buffer") == (folder / "a" / "b" / "f.txt").resolve()
    assert inside(folder, "a/../g.txt", "buffer") == (folder / "g.txt").resolve()  # '..' that stays inside
    os.symlink(folder / "g.txt", folder / "a" / "link.txt")  # a link inside the folder is fine
    assert inside(folder, "a/link.txt", "image") == (folder / "g.txt").resolve()


@pytest.mark.parametrize("rel", ["../x.bin", "a/../../x.bin", "/etc/passwd", "out/x.bin"])
def test_inside_refuses_what_leaves_the_folder(tmp_path, rel):
    folder = _tree(tmp_path / "asset")
    os.symlink(tmp_path, folder / "out")  # a link that leads out of it
    with pytest.raises(UnsafePathError, match=r"buffer .* refused: it resolves .* outside the folder"):
        inside(folder, rel, "buffer")
    with pytest.raises(RunError):
        inside(folder, rel, "buffer", error=RunError)


def test_inside_refuses_a_sibling_folder_sharing_the_prefix(tmp_path):
    (tmp_path / "asset").mkdir()
    (tmp_path / "asset2").mkdir()
    with pytest.raises(UnsafePathError):
        inside(tmp_path / "asset", "../asset2/x", "uri")


def test_open_nofollow_opens_a_file_and_refuses_a_link(tmp_path):
    f = tmp_path / "f.txt"
    f.write_text("hello")
    fd = open_nofollow(f)
    try:
        assert os.read(fd, 10) == b"hello"
    finally:
        os.close(fd)
    os.symlink(f, tmp_path / "link")
    with pytest.raises(UnsafePathError, match="is a symbolic link"):
        open_nofollow(tmp_path / "link")
    with pytest.raises(FileNotFoundError):  # other errors are the OS's
        open_nofollow(tmp_path / "missing")


def test_open_nofollow_writes_with_flags_and_mode(tmp_path):
    fd = open_nofollow(tmp_path / "new", os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    os.write(fd, b"abc")
    os.close(fd)
    assert (tmp_path / "new").read_bytes() == b"abc"
    assert (tmp_path / "new").stat().st_mode & 0o777 == 0o600 & ~_umask()


def _umask() -> int:
    old = os.umask(0)
    os.umask(old)
    return old


def test_read_text_reads_utf8_up_to_the_limit(tmp_path):
    f = tmp_path / "t.txt"
    f.write_text("héllo\n", encoding="utf-8")
    assert read_text(f) == "héllo\n"
    assert read_text(f, limit=len("héllo\n".encode())) == "héllo\n"  # exactly the limit is fine
    with pytest.raises(UnsafePathError, match="larger than"):
        read_text(f, limit=3)


def test_read_text_refuses_a_link_unless_asked_to_follow(tmp_path):
    f = tmp_path / "t.txt"
    f.write_text("x")
    os.symlink(f, tmp_path / "l.txt")
    with pytest.raises(RunError, match="symbolic link"):
        read_text(tmp_path / "l.txt", RunError)
    assert read_text(tmp_path / "l.txt", follow=True) == "x"


def test_read_text_errors_name_the_path(tmp_path):
    with pytest.raises(RunError, match="cannot be read") as e:
        read_text(tmp_path / "missing.json", RunError)
    assert "missing.json" in str(e.value)
    (tmp_path / "b.bin").write_bytes(b"ab\xffcd")
    with pytest.raises(RunError, match=r"not UTF-8 text \(byte 2\)"):
        read_text(tmp_path / "b.bin", RunError)


def test_read_text_refuses_a_folder_with_the_callers_error(tmp_path):
    with pytest.raises(RunError, match="not a regular file"):
        read_text(tmp_path, RunError)


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="no FIFOs on this platform")
def test_read_text_refuses_a_fifo_without_blocking(tmp_path):
    os.mkfifo(tmp_path / "fifo")
    with pytest.raises(UnsafePathError, match="not a regular file"):
        read_text(tmp_path / "fifo")


def test_read_json_parses_and_checks_the_type(tmp_path):
    f = tmp_path / "m.json"
    f.write_text(json.dumps({"a": [1, 2]}))
    assert read_json(f) == {"a": [1, 2]}
    f.write_text("[1, 2]")
    assert read_json(f, expect=list) == [1, 2]
    with pytest.raises(RunError, match="expected a JSON object, got list"):
        read_json(f, RunError)
    f.write_text('"s"')
    with pytest.raises(UnsafePathError, match="expected a JSON list, got str"):
        read_json(f, expect=list)


@pytest.mark.parametrize(("text", "match"), [("{", "invalid JSON"), ("", "invalid JSON"), ("[" * 200_000, "nested")])
def test_read_json_refuses_what_is_not_json(tmp_path, text, match):
    f = tmp_path / "m.json"
    f.write_text(text)
    with pytest.raises(RunError, match=match):
        read_json(f, RunError)


def test_printable_escapes_control_characters_and_cuts(tmp_path):
    assert printable("plain text ü") == "plain text ü"
    assert printable("\x1b[31mred\x1b[0m") == "\\x1b[31mred\\x1b[0m"
    assert printable("a\nb\tc\r") == "a\\nb\\tc\\r"
    assert printable(42) == "42"
    long = printable("x" * 500)
    assert len(long) == 200 and long.endswith("...")
    assert printable("x" * 200) == "x" * 200  # exactly the limit: uncut
    assert printable("x" * 500, None) == "x" * 500
    assert len(printable("\x00" * 100, 50)) == 50  # the limit counts the escaped text


def test_printable_lines_keeps_the_lines_and_escapes_within_them():
    assert printable_lines("a\x1b\n" + "b" * 300) == "a\\x1b\n" + "b" * 300  # no cut per line
    assert printable_lines("one\r\ntwo").split("\n") == ["one\\r", "two"]
