"""Output files and folders: a path that names a folder, a device or a FIFO is bad input and is
never replaced, and what is written has the permissions any new file of the user's gets (not
the private ones of a temporary file)."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from sloshplan.errors import SceneError
from sloshplan.outputs import check_output_file, check_output_folder, public_mode, umask, write_file_atomic
from sloshplan.pipeline import cli

SCENES = Path(__file__).resolve().parent.parent / "data" / "scenes"


def _motion_csv(path: Path) -> Path:
    t = np.linspace(0.0, 1.0, 101)
    x = 0.1 * np.sin(np.pi * t / 2.0) ** 2
    rows = "\n".join(f"{a:.4f},{b:.6f},0,0,0" for a, b in zip(t, x))
    path.write_text("t_s,x_m,y_m,z_m,theta_rad\n" + rows + "\n")
    return path


def _simulate(tmp_path: Path, out: Path):
    return CliRunner().invoke(cli.app, ["simulate", str(_motion_csv(tmp_path / "m.csv")), "--radius-m", "0.035",
                                        "--fill-height-m", "0.05", "-o", str(out)])


def test_the_umask_is_the_processes():
    mask = os.umask(0o022)
    os.umask(mask)
    assert umask() == mask
    assert public_mode() == 0o666 & ~mask and public_mode(folder=True) == 0o777 & ~mask


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="needs FIFOs")
def test_simulate_into_a_fifo_a_folder_or_below_a_file_is_bad_input_and_replaces_nothing(tmp_path):
    fifo = tmp_path / "fifo.csv"
    os.mkfifo(fifo)
    a_file = tmp_path / "a_file"
    a_file.write_text("kept")
    for out, words in ((fifo, "not a regular file"), (tmp_path, "is a folder"), (a_file / "eta.csv", "not a folder")):
        res = _simulate(tmp_path, out)
        assert res.exit_code == 2, (out, res.output)
        assert words in res.output and "-o" in res.output and len(res.output.strip().splitlines()) == 1
    assert stat.S_ISFIFO(os.stat(fifo).st_mode) and a_file.read_text() == "kept"
    assert not list(tmp_path.glob(".*.tmp"))


def test_simulate_writes_a_file_with_the_usual_permissions(tmp_path):
    out = tmp_path / "deeper" / "eta.csv"
    res = _simulate(tmp_path, out)
    assert res.exit_code == 0, res.output
    assert stat.S_IMODE(out.stat().st_mode) == public_mode()
    assert out.read_text().startswith("t_s,eta_0_m\n")


def test_write_file_atomic_leaves_nothing_when_the_writer_fails(tmp_path):
    target = tmp_path / "out.txt"
    target.write_text("before")

    def fail(fh) -> None:
        fh.write("half")
        raise RuntimeError("writer failed")

    with pytest.raises(RuntimeError):
        write_file_atomic(target, "-o", fail)
    assert target.read_text() == "before" and sorted(p.name for p in tmp_path.iterdir()) == ["out.txt"]
    write_file_atomic(target, "-o", lambda fh: fh.write("after"))
    assert target.read_text() == "after" and stat.S_IMODE(target.stat().st_mode) == public_mode()


def test_output_checks_name_the_key(tmp_path):
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    check_output_file(tmp_path / "new" / "f.csv", "-o")  # can be made
    check_output_folder(tmp_path / "new" / "deeper", "--out-dir")
    for call, path in ((check_output_file, tmp_path), (check_output_folder, a_file),
                       (check_output_folder, a_file / "sub"), (check_output_file, a_file / "f.csv")):
        with pytest.raises(SceneError) as err:
            call(path, "--key")
        assert err.value.key == "--key" and "--key" in str(err.value)


def test_bench_into_a_file_is_refused_before_it_starts(tmp_path):
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    res = CliRunner().invoke(cli.app, ["bench", "-o", str(a_file)])
    assert res.exit_code == 2 and "--out-dir" in res.output and a_file.read_text() == "x"


@pytest.mark.slow
def test_a_runs_output_folder_has_the_usual_permissions(tmp_path):
    out = tmp_path / "out"
    res = CliRunner().invoke(cli.app, ["run", str(SCENES / "trajectory_1a_4.yaml"), "-o", str(out)])
    assert res.exit_code == 0, res.output
    assert stat.S_IMODE(out.stat().st_mode) == public_mode(folder=True)
    assert all(stat.S_IMODE(p.stat().st_mode) == public_mode() for p in out.rglob("*") if p.is_file())
