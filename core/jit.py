"""CasADi just-in-time compilation settings shared by the stages.

CasADi's shell compiler writes its C source and objects into the working directory unless told
otherwise; here they go into one private temporary folder per process, removed at exit.
"""

from __future__ import annotations

import atexit
import shutil
import tempfile
from functools import lru_cache
from typing import Any


@lru_cache(maxsize=1)
def jit_directory() -> str:
    """A private temporary folder for this process' compiled functions (removed at exit)."""
    path = tempfile.mkdtemp(prefix="sloshplan-jit-")
    atexit.register(shutil.rmtree, path, ignore_errors=True)
    return path + "/"


def casadi_jit_options(compiler: str = "gcc", flags: list[str] | tuple[str, ...] = ("-O1",)) -> dict[str, Any]:
    """Function options that compile with the system C compiler into `jit_directory()`."""
    return {"jit": True, "compiler": "shell", "jit_cleanup": False, "jit_temp_suffix": True,
            "jit_options": {"compiler": compiler, "flags": list(flags), "directory": jit_directory(),
                            "cleanup": False}}
