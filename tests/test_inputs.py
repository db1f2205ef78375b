"""Inputs that are not regular files (FIFO, socket, device, folder) or cannot be read are
refused in one line before anything opens them (an open() on a FIFO would block)."""

from __future__ import annotations

import builtins
import errno
import os
import shutil
import socket
from pathlib import Path

import pytest

from fieldeval import cli
from fieldeval.errors import FieldevalError
from fieldeval.inputs import open_regular_file, read_input_text, require_folder, require_regular_file
from fieldeval.logs import open_log

SAMPLE = Path(__file__).resolve().parent.parent / "sample_logs" / "zhou2021_E1.mcap"


@pytest.fixture
def fifo(tmp_path):
    path = tmp_path / "pipe.mcap"
    os.mkfifo(path)
    return path


def test_fifo_is_refused_everywhere(fifo, tmp_path, capsys):
    with pytest.raises(FieldevalError, match=r"pipe\.mcap: is a FIFO \(named pipe\), not a regular file"):
        open_log(fifo)
    with pytest.raises(FieldevalError, match="is a FIFO"):
        require_regular_file(fifo, "valve_fit file")
    assert cli.main(["inspect", str(fifo)]) == 2
    assert cli.main(["run", str(fifo), "--out", str(tmp_path / "o")]) == 2
    assert cli.main(["run", str(SAMPLE), "--pipeline", str(fifo), "--out", str(tmp_path / "o")]) == 2
    assert cli.main(["inspect", str(SAMPLE), "--pipeline", str(fifo)]) == 2
    err = [x for x in capsys.readouterr().err.splitlines() if "error" in x]
    assert len(err) == 4 and all("is a FIFO" in x for x in err)


def test_socket_device_and_folder_are_refused(tmp_path):
    sock_path = tmp_path / "s.mcap"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        s.bind(str(sock_path))
        with pytest.raises(FieldevalError, match="is a socket"):
            open_log(sock_path)
    finally:
        s.close()
    with pytest.raises(FieldevalError, match="is a character device"):
        open_log("/dev/zero")
    with pytest.raises(FieldevalError, match="is a folder, not a regular file"):
        require_regular_file(tmp_path, "pipeline file")
    with pytest.raises(FieldevalError, match="no such file"):
        require_regular_file(tmp_path / "nope.toml", "pipeline file")


def test_fifo_inside_a_bag_folder_is_refused(tmp_path):
    bag = tmp_path / "bag"
    bag.mkdir()
    (bag / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
    os.mkfifo(bag / "bag_0.db3")
    with pytest.raises(FieldevalError, match=r"bag_0\.db3 is a FIFO"):
        open_log(bag)
    with pytest.raises(FieldevalError, match="is a FIFO"):
        require_folder(bag, "log")


def test_unreadable_log_is_one_line(tmp_path, monkeypatch):
    """As root chmod 000 does not stop reading: EACCES is simulated at open()."""
    path = tmp_path / "locked.mcap"
    shutil.copy(SAMPLE, path)
    real_open = builtins.open

    def fake_open(file, *args, **kwargs):
        if Path(str(file)) == path:
            raise PermissionError(errno.EACCES, "Permission denied", str(file))
        return real_open(file, *args, **kwargs)

    monkeypatch.setattr(builtins, "open", fake_open)
    with pytest.raises(FieldevalError, match=r"locked\.mcap: cannot be read \(permission denied\)"):
        open_log(path)
    with pytest.raises(FieldevalError, match=r"cannot be read \(permission denied\)"):
        open_regular_file(path, "log")


def test_unstatable_path_is_one_line(tmp_path, monkeypatch):
    path = tmp_path / "x.mcap"
    path.write_bytes(b"x")
    real_stat = os.stat

    def fake_stat(p, *args, **kwargs):
        if Path(p) == path:
            raise PermissionError(errno.EACCES, "Permission denied", str(p))
        return real_stat(p, *args, **kwargs)

    monkeypatch.setattr(os, "stat", fake_stat)
    with pytest.raises(FieldevalError, match="permission denied"):
        require_regular_file(path, "valve_fit file")
    with pytest.raises(FieldevalError, match="permission denied"):
        open_log(path)


def test_not_a_log_and_not_text(tmp_path, capsys):
    (tmp_path / "a.mcap").write_bytes(b"hello, not a log")
    assert cli.main(["inspect", str(tmp_path / "a.mcap")]) == 2
    assert "not an MCAP file or ROS bag" in capsys.readouterr().err
    (tmp_path / "b.toml").write_bytes(b"\xff\xfe")
    with pytest.raises(FieldevalError, match=r"b\.toml: not utf-8 text \(byte 0\)"):
        read_input_text(tmp_path / "b.toml", "pipeline file")
    with pytest.raises(ValueError):
        open_regular_file(tmp_path / "b.toml", "x", "wb")
