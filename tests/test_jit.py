"""The compile cache: libraries named by source or by key, built once, and a compile that the
run's time budget cuts short finishes in the background for the next run."""

from __future__ import annotations

import time

import pytest

from sloshplan import budget, jit

pytestmark = pytest.mark.skipif(__import__("shutil").which("gcc") is None, reason="needs a C compiler")

BACKGROUND_WAIT_S = 60.0


def test_keyed_library_never_generates_the_source_on_a_hit(tmp_path, monkeypatch):
    monkeypatch.setenv("SLOSHPLAN_CACHE_DIR", str(tmp_path))
    calls = []

    def source() -> str:
        calls.append(1)
        return "int one(void) { return 1; }\n"

    lib, hit = jit.keyed_library("k", "shape A", source)
    assert not hit and lib.exists() and calls == [1]
    again, hit = jit.keyed_library("k", "shape A", source)
    assert hit and again == lib and calls == [1]
    other, hit = jit.keyed_library("k", "shape B", source)
    assert not hit and other != lib and calls == [1, 1]


def test_a_compile_past_the_budget_finishes_in_the_background(tmp_path, monkeypatch):
    monkeypatch.setenv("SLOSHPLAN_CACHE_DIR", str(tmp_path))
    # Enough C that gcc needs longer than the few milliseconds left in the budget.
    body = "\n".join(f"double f{i}(double x) {{ return x * {i}.5 + {i}; }}" for i in range(20000))
    monkeypatch.setattr(budget, "remaining_s", lambda: 0.01)  # the run's budget nearly used up
    with pytest.raises(RuntimeError, match="time budget"):
        jit.compiled_library(body, "slow")
    monkeypatch.undo()
    monkeypatch.setenv("SLOSHPLAN_CACHE_DIR", str(tmp_path))
    deadline = time.monotonic() + BACKGROUND_WAIT_S
    while time.monotonic() < deadline and not list(tmp_path.glob("slow_*.so")):
        time.sleep(0.2)
    assert list(tmp_path.glob("slow_*.so")), "the detached compile did not finish"
    lib, hit = jit.compiled_library(body, "slow")
    assert hit and lib.exists()
    assert not list(tmp_path.glob("build-*"))  # its build folder is gone
