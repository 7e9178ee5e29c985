"""Input files are read with a bound: a scene, a tray-motion CSV or a URDF that is too large, a
folder, a pipe or a device is refused with one line naming it (exit 2), never read whole, never
a hang. The CLI cases run in a fresh interpreter under a 1 GiB address-space limit."""

from __future__ import annotations

import os
import resource
import subprocess
import sys
from pathlib import Path

import pytest

from sloshplan.errors import InputFileError
from sloshplan.inputs import SCENE_FILE_MAX_BYTES, decode_text, read_input
from sloshplan.pipeline.scene import load_scene
from sloshplan.robot import urdf
from sloshplan.stages.motion import read_motion_csv

ROOT = Path(__file__).resolve().parents[1]
SCENES = ROOT / "data" / "scenes"
ADDRESS_SPACE_BYTES = 1024**3
HANG_GUARD_S = 60.0
"""A hang guard only (a shared 2-core machine); the refusals take about a second."""
HEADER = "t_s,x_m,y_m,z_m,theta_rad"


def _limit_memory() -> None:  # runs in the child before exec
    resource.setrlimit(resource.RLIMIT_AS, (ADDRESS_SPACE_BYTES, ADDRESS_SPACE_BYTES))


def _cli(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-m", "sloshplan.pipeline.cli", *args], capture_output=True, text=True,
                          timeout=HANG_GUARD_S, env=env, preexec_fn=_limit_memory)


def test_read_input_reads_a_file_up_to_its_limit(tmp_path):
    f = tmp_path / "a.txt"
    f.write_bytes(b"x" * 100)
    assert read_input(f, max_bytes=100, what="thing") == b"x" * 100
    with pytest.raises(InputFileError, match=r"a\.txt: larger than 99 bytes, the most a thing may be") as info:
        read_input(f, max_bytes=99, what="thing", key="some.key")
    assert info.value.key == "some.key" and info.value.file == str(f)
    assert str(info.value).startswith("some.key: ")


def test_read_input_refuses_what_is_not_a_regular_file(tmp_path):
    with pytest.raises(InputFileError, match="no such thing"):
        read_input(tmp_path / "absent", max_bytes=10, what="thing")
    with pytest.raises(InputFileError, match="is a folder, not a thing"):
        read_input(tmp_path, max_bytes=10, what="thing")
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)  # opening it would wait for a writer for ever
    with pytest.raises(InputFileError, match="not a regular file"):
        read_input(fifo, max_bytes=10, what="thing")
    with pytest.raises(InputFileError, match="not a regular file"):
        read_input("/dev/zero", max_bytes=10, what="thing")


def test_decode_text_drops_a_byte_order_mark_and_names_the_first_bad_byte(tmp_path):
    assert decode_text("\ufeffname: x".encode("utf-8"), "s.yaml", what="scene file") == "name: x"
    with pytest.raises(InputFileError, match=r"s\.yaml: the scene file is not UTF-8 text \(byte 3\)"):
        decode_text(b"abc\xff", "s.yaml", what="scene file")


def test_a_scene_file_past_the_limit_is_refused_before_it_is_parsed(tmp_path):
    text = (SCENES / "semicircle.yaml").read_text()
    ok = tmp_path / "ok.yaml"
    ok.write_text(text)
    assert load_scene(ok).name == "semicircle"
    big = tmp_path / "big.yaml"
    big.write_text(text + "#" * SCENE_FILE_MAX_BYTES)
    with pytest.raises(InputFileError, match=r"big\.yaml: larger than 1 MiB, the most a scene file may be"):
        load_scene(big)


def test_a_urdf_past_the_limit_names_robot_model(tmp_path, monkeypatch):
    src = ROOT / "data" / "robots"
    path = next(src.glob("*.urdf"))
    assert len(urdf.extract_chain(path).joint_names) == 6  # read under the real limit
    monkeypatch.setattr(urdf, "URDF_FILE_MAX_BYTES", path.stat().st_size - 1)
    with pytest.raises(InputFileError, match=r"^robot\.model: .*larger than") as info:
        urdf.extract_chain(path)
    assert info.value.key == "robot.model"


def test_motion_csv_lines_end_in_any_convention_and_keep_their_numbers(tmp_path):
    rows = [f"{0.1 * k:.1f},{0.01 * k},0,0,0" for k in range(8)]
    for name, end in (("lf", "\n"), ("crlf", "\r\n"), ("cr", "\r")):
        f = tmp_path / f"{name}.csv"
        f.write_bytes((end.join([HEADER, *rows]) + end).encode())
        motion = read_motion_csv(f)
        assert motion.t_s.tolist() == pytest.approx([0.1 * k for k in range(8)])
        assert motion.r_m[:, 0].tolist() == pytest.approx([0.01 * k for k in range(8)])
    bad = tmp_path / "bad.csv"
    bad.write_text("\n".join([HEADER, *rows[:3], "", rows[3].replace("0.03", "x"), *rows[4:]]) + "\n")
    with pytest.raises(InputFileError, match=r"line 6: x_m is not a number \('x'\)"):
        read_motion_csv(bad)


@pytest.mark.parametrize("command", [["run", "/dev/zero", "-o", "OUT"], ["check", "/dev/zero"],
                                     ["simulate", "/dev/zero", "--radius-m", "0.03", "--fill-height-m", "0.05",
                                      "-o", "OUT"]])
def test_the_cli_refuses_a_device_in_one_line(tmp_path, command):
    args = [str(tmp_path / "out") if a == "OUT" else a for a in command]
    proc = _cli(*args)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "/dev/zero: not a regular file" in lines[0]
    assert not (tmp_path / "out").exists()


def test_the_cli_refuses_an_oversized_scene_in_one_line(tmp_path):
    big = tmp_path / "big.yaml"
    big.write_text((SCENES / "semicircle.yaml").read_text() + "#" * (64 * SCENE_FILE_MAX_BYTES))
    proc = _cli("run", str(big), "-o", str(tmp_path / "out"))
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.strip() == f"sloshplan: bad input: {big}: larger than 1 MiB, the most a scene file may be"
    assert not (tmp_path / "out").exists()


def test_robot_model_naming_a_folder_or_a_fifo_says_what_it_is(tmp_path):
    from sloshplan.robot.model import load_robot

    fifo = tmp_path / "arm.urdf"
    os.mkfifo(fifo)
    with pytest.raises(InputFileError, match=r"^robot\.model: .*arm\.urdf: not a regular file") as info:
        load_robot(str(fifo))
    assert info.value.key == "robot.model"
    with pytest.raises(InputFileError, match=r"is a folder, not a URDF file"):
        load_robot(str(tmp_path))
    with pytest.raises(InputFileError, match="no such URDF file"):
        load_robot(str(tmp_path / "absent.urdf"))
