"""The on/off environment switches (SLOSHPLAN_OCP_JIT, ...), read in one place.

A value that is none of the words below is bad input naming the variable: `SLOSHPLAN_OCP_JIT=of`
meant off and was taken as on, silently. Every command of the CLI checks them all before it
starts (`check_switches`), so a typo never surfaces after a plan, at export.
"""

from __future__ import annotations

import os

from sloshplan.errors import SceneError

ON = ("1", "on", "true", "yes")
OFF = ("0", "off", "false", "no")

OCP_JIT_ENV = "SLOSHPLAN_OCP_JIT"
"""auto scenes compile their OCP (on, the default) or solve on the CasADi virtual machine (off)."""
NATIVE_ENV = "SLOSHPLAN_NATIVE"
"""Load the builds `sloshplan prepare` made for this CPU (on, the default) or not (off)."""
CASADI_JIT_ENV = "SLOSHPLAN_CASADI_JIT"
"""The NL check's RK4 step: auto (the default: long checks compiled), on or off."""
PLOT_FORK_ENV = "SLOSHPLAN_PLOT_FORK"
"""A forked child draws most figures while the export writes its files (on, the default), or not."""

SWITCHES = {OCP_JIT_ENV: ("on", ()), NATIVE_ENV: ("on", ()), CASADI_JIT_ENV: ("auto", ("auto",)),
            PLOT_FORK_ENV: ("on", ())}
"""Each switch: its default and the words it takes besides ON and OFF."""


def switch(name: str) -> str:
    """'on', 'off' (or another word the switch takes) for the environment variable `name`;
    unset or empty: its default. Anything else raises SceneError naming it (exit 2)."""
    default, extra = SWITCHES[name]
    raw = os.environ.get(name, "").strip().lower()
    if not raw:
        return default
    if raw in ON:
        return "on"
    if raw in OFF:
        return "off"
    if raw in extra:
        return raw
    words = ", ".join((*ON, *OFF, *extra))
    raise SceneError(f"{name}={os.environ[name]!r}: not a switch value; use one of {words}", key=name)


def check_switches() -> None:
    """Read every switch once (SceneError for the first one that is not a switch value)."""
    for name in SWITCHES:
        switch(name)


__all__ = ["ON", "OFF", "OCP_JIT_ENV", "NATIVE_ENV", "CASADI_JIT_ENV", "PLOT_FORK_ENV", "SWITCHES", "switch",
           "check_switches"]
