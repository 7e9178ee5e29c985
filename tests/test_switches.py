"""The on/off environment switches: the words they take, and a typo as bad input naming the
variable before a command starts (SLOSHPLAN_OCP_JIT=of used to be taken as on)."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from sloshplan import switches
from sloshplan.errors import SceneError
from sloshplan.pipeline import cli

SCENE = Path(__file__).resolve().parent.parent / "data" / "scenes" / "trajectory_1a_4.yaml"


@pytest.mark.parametrize("name", sorted(switches.SWITCHES))
def test_every_switch_takes_the_on_and_off_words_and_its_default(monkeypatch, name):
    default, extra = switches.SWITCHES[name]
    monkeypatch.delenv(name, raising=False)
    assert switches.switch(name) == default
    for word in (*switches.ON, "ON", " Yes "):
        monkeypatch.setenv(name, word)
        assert switches.switch(name) == "on"
    for word in (*switches.OFF, "Off", "FALSE"):
        monkeypatch.setenv(name, word)
        assert switches.switch(name) == "off"
    for word in extra:
        monkeypatch.setenv(name, word.upper())
        assert switches.switch(name) == word
    monkeypatch.setenv(name, "")
    assert switches.switch(name) == default
    for typo in ("of", "2", "maybe", "auto" if "auto" not in extra else "automatic"):
        monkeypatch.setenv(name, typo)
        with pytest.raises(SceneError) as err:
            switches.switch(name)
        assert err.value.key == name and name in str(err.value) and err.value.exit_code == 2


def test_a_typo_in_a_switch_is_bad_input_before_the_command_starts(monkeypatch, tmp_path):
    monkeypatch.setenv(switches.OCP_JIT_ENV, "of")
    out = tmp_path / "out"
    res = CliRunner().invoke(cli.app, ["run", str(SCENE), "-o", str(out)])
    assert res.exit_code == 2 and not out.exists()
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "SLOSHPLAN_OCP_JIT='of'" in lines[0]
