"""hcdrnn.fileio: the one TOML reader, the one atomic writer, the output-path checks."""

import os
import stat

import pytest

from hcdrnn import fileio
from hcdrnn.errors import ConfigError
from hcdrnn.fileio import atomic_write, check_output_dir, check_output_file, read_toml, write_text


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def test_atomic_write_round_trips_text_bytes_and_writers(tmp_path):
    assert write_text(tmp_path / "a" / "b.txt", "héllo\n") == tmp_path / "a" / "b.txt"  # directory created
    assert (tmp_path / "a" / "b.txt").read_text(encoding="utf-8") == "héllo\n"
    atomic_write(tmp_path / "c.bin", b"\x00\x01")
    assert (tmp_path / "c.bin").read_bytes() == b"\x00\x01"
    atomic_write(tmp_path / "d.txt", lambda tmp: tmp.write_text("from a writer"))
    assert (tmp_path / "d.txt").read_text() == "from a writer"
    assert stat.S_IMODE((tmp_path / "d.txt").stat().st_mode) == 0o666 & ~_umask()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "c.bin", "d.txt"]  # no temporary left


def test_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path):
    target = tmp_path / "x.txt"
    target.write_text("old")

    def half_then_fail(tmp):
        tmp.write_text("half")
        raise RuntimeError("disk on fire")

    with pytest.raises(RuntimeError, match="disk on fire"):
        atomic_write(target, half_then_fail)
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["x.txt"]


def test_atomic_write_fsyncs_the_file_and_the_directory(tmp_path, monkeypatch):
    synced = []
    real = os.fsync
    monkeypatch.setattr(fileio.os, "fsync", lambda fd: (synced.append(os.path.isdir(f"/proc/self/fd/{fd}")), real(fd)))
    write_text(tmp_path / "y.txt", "z")
    assert synced == [False, True]  # the temporary file, then the directory after the rename


def test_read_toml_validates_keys_and_types(tmp_path):
    good = tmp_path / "good.toml"
    good.write_text('name = "n"\n[sec]\nx = 1\n')
    assert read_toml(good, "config file", {"name": str, "sec": dict}) == {"name": "n", "sec": {"x": 1}}
    assert read_toml(good) == {"name": "n", "sec": {"x": 1}}  # no key list: no check
    with pytest.raises(ConfigError, match=r"^unknown config keys/sections \['sec'\] in '.*good.toml'; valid: \['name'\]$"):
        read_toml(good, "config file", {"name": str})
    with pytest.raises(ConfigError, match=r"^\[name\] in '.*good.toml' must be a table, got 'n'$"):
        read_toml(good, "config file", {"name": dict, "sec": dict})
    with pytest.raises(ConfigError, match=r"^sec in '.*good.toml' must be a string, got \{'x': 1\}$"):
        read_toml(good, "config file", {"name": str, "sec": str})
    with pytest.raises(ConfigError, match=r"^study file '.*none.toml' not found$"):
        read_toml(tmp_path / "none.toml", "study file")
    (tmp_path / "bad.toml").write_text("[sec\n")
    with pytest.raises(ConfigError, match=r"^cannot read sweep file '.*bad.toml': "):
        read_toml(tmp_path / "bad.toml", "sweep file")


def test_output_checks_accept_writable_paths_and_create_nothing(tmp_path):
    check_output_file(tmp_path / "new" / "deeper" / "x.h5", "--out")
    check_output_file(tmp_path / "x.h5", "--out")
    check_output_dir(tmp_path / "run" / "tb", "--logdir")
    check_output_dir(tmp_path, "--out")
    assert list(tmp_path.iterdir()) == []


def test_output_checks_refuse_what_cannot_be_written(tmp_path, monkeypatch):
    (tmp_path / "file").write_text("")
    (tmp_path / "dir").mkdir()
    cases = [
        (lambda: check_output_file(tmp_path / "dir", "--out"), f"--out '{tmp_path}/dir': is a directory, not a file name"),
        (lambda: check_output_file(tmp_path / "file" / "x.h5", "--csv"),
         f"--csv '{tmp_path}/file/x.h5': cannot create '{tmp_path}/file': '{tmp_path}/file' is not a directory"),
        (lambda: check_output_dir(tmp_path / "file", "--out"), f"--out '{tmp_path}/file': is a file, not a directory"),
        (lambda: check_output_dir(tmp_path / "file" / "a" / "b", "--logdir"),
         f"--logdir '{tmp_path}/file/a/b': cannot create '{tmp_path}/file/a/b': '{tmp_path}/file' is not a directory"),
    ]
    for call, message in cases:
        with pytest.raises(ConfigError) as info:
            call()
        assert str(info.value) == message
    # a read-only directory (os.access is what the check asks; root passes every permission bit)
    real = os.access
    monkeypatch.setattr(fileio.os, "access", lambda p, mode: False if os.fspath(p) == str(tmp_path / "dir") else real(p, mode))
    with pytest.raises(ConfigError, match=r"cannot create '.*dir/new': '.*dir' \(not writable\)"):
        check_output_dir(tmp_path / "dir" / "new", "--out")
    with pytest.raises(ConfigError, match=r"--out '.*dir': cannot write into '.*dir' \(not writable\)"):
        check_output_dir(tmp_path / "dir", "--out")
