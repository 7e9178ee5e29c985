"""The compile cache: libraries named by source or by key, built once, and a compile that the
run's time budget cuts short finishes in the background for the next run."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from sloshplan import budget, jit
from sloshplan.errors import SceneError

pytestmark = pytest.mark.skipif(__import__("shutil").which("gcc") is None, reason="needs a C compiler")

BACKGROUND_WAIT_S = 240.0  # gcc on a loaded 2-core machine


def test_keyed_library_never_generates_the_source_on_a_hit(tmp_path, monkeypatch):
    monkeypatch.setenv("SLOSHPLAN_CACHE_DIR", str(tmp_path))
    calls = []

    def source() -> str:
        calls.append(1)
        return "int one(void) { return 1; }\n"

    assert not jit.keyed_library_path("k", "shape A").exists()
    lib, hit = jit.keyed_library("k", "shape A", source)
    assert not hit and lib.exists() and calls == [1] and jit.keyed_library_path("k", "shape A") == lib
    again, hit = jit.keyed_library("k", "shape A", source)
    assert hit and again == lib and calls == [1]
    other, hit = jit.keyed_library("k", "shape B", source)
    assert not hit and other != lib and calls == [1, 1]


def test_a_compile_past_the_budget_finishes_in_the_background(tmp_path, monkeypatch):
    monkeypatch.setenv("SLOSHPLAN_CACHE_DIR", str(tmp_path))
    # Enough C that gcc needs longer than the few milliseconds left in the budget.
    body = "\n".join(f"double f{i}(double x) {{ return x * {i}.5 + {i}; }}" for i in range(4000))
    monkeypatch.setattr(budget, "remaining_s", lambda: 0.01)  # the run's budget nearly used up
    with pytest.raises(RuntimeError, match="time budget"):
        jit.compiled_library(body, "slow")
    monkeypatch.undo()
    monkeypatch.setenv("SLOSHPLAN_CACHE_DIR", str(tmp_path))
    # The compiler renames the library into place and then removes its build folder: wait for both.
    deadline = time.monotonic() + BACKGROUND_WAIT_S
    def done() -> bool:
        return bool(list(tmp_path.glob("slow_*.so"))) and not list(tmp_path.glob("build-*"))

    while time.monotonic() < deadline and not done():
        time.sleep(0.2)
    assert list(tmp_path.glob("slow_*.so")), "the detached compile did not finish"
    assert not list(tmp_path.glob("build-*")), "the detached compile left its build folder"
    lib, hit = jit.compiled_library(body, "slow")
    assert hit and lib.exists()


def test_a_background_compile_keeps_the_lock_and_a_second_run_does_not_compile_again(tmp_path, monkeypatch):
    """While the compiler a timed-out run left behind is still working, another run asking for the
    same library waits for it within its own budget share, then goes on without it (RuntimeError,
    the caller's VM fallback); it never starts a second compile of the same library."""
    monkeypatch.setenv("SLOSHPLAN_CACHE_DIR", str(tmp_path))
    body = "\n".join(f"double g{i}(double x) {{ return x * {i}.25 - {i}; }}" for i in range(8000))
    calls = []

    def source() -> str:
        calls.append(1)
        return body

    monkeypatch.setattr(budget, "remaining_s", lambda: 0.01)
    with pytest.raises(RuntimeError, match="time budget"):
        jit.keyed_library("held", "shape", source)
    assert calls == [1]
    monkeypatch.setattr(budget, "remaining_s", lambda: 0.2)  # 0.1 s of wait for the lock
    t0 = time.monotonic()
    with pytest.raises(RuntimeError, match="another process is"):
        jit.keyed_library("held", "shape", source)
    assert calls == [1] and time.monotonic() - t0 < BACKGROUND_WAIT_S
    monkeypatch.setattr(budget, "remaining_s", lambda: float("inf"))
    lib, hit = jit.keyed_library("held", "shape", source)  # waits for the detached compile
    assert hit and lib.exists() and calls == [1]


def test_after_one_compile_overran_the_run_compiles_nothing_else(tmp_path, monkeypatch):
    """One background compile per run: a later problem of the same run (a fallback solver, a
    model switch) goes straight to the virtual machine instead of waiting for gcc again; a new
    run (another budget) compiles again."""
    monkeypatch.setenv("SLOSHPLAN_CACHE_DIR", str(tmp_path))
    body = "\n".join(f"double h{i}(double x) {{ return x * {i}.75 + 1; }}" for i in range(4000))
    with budget.activate(budget.Budget(max_run_s=600.0)):
        monkeypatch.setattr(budget, "remaining_s", lambda: 0.01)  # this run's budget nearly used up
        with pytest.raises(jit.CompileTimeout) as first:
            jit.keyed_library("first", "shape", lambda: body)
        with pytest.raises(jit.NotCompiled, match="earlier compile of this run") as second:
            jit.keyed_library("second", "shape", lambda: "int two(void) { return 2; }\n")
    assert first.value.reason == "budget" and second.value.reason == "second"
    monkeypatch.setattr(budget, "remaining_s", lambda: float("inf"))
    lib, hit = jit.keyed_library("second", "shape", lambda: "int two(void) { return 2; }\n")
    assert not hit and lib.exists()


def test_the_compile_estimate_is_the_slowest_recent_rate_of_the_same_flags(tmp_path):
    """kB times the slowest of the last RATE_SAMPLES rates (s/kB) logged with the same flags;
    small compiles (gcc's start-up) and malformed lines do not count; without a log, the default."""
    assert jit.compile_estimate_s(100.0, ("-O1",), tmp_path) == pytest.approx(100.0 * jit.DEFAULT_RATE_S_PER_KB)
    lines = ["200.0 2000000000 -O1",  # 0.01 s/kB
             "100.0 3000000000 -O1",  # 0.03 s/kB: the slowest
             "10.0 9000000000 -O1",  # 0.9 s/kB but too small to count
             "300.0 90000000000 -O2",  # other flags
             "garbage", "400.0 x -O1"]
    (tmp_path / jit.COMPILE_RATE_LOG).write_text("\n".join(lines) + "\n")
    assert jit.compile_estimate_s(1000.0, ("-O1",), tmp_path) == pytest.approx(30.0)
    assert jit.compile_estimate_s(1000.0, ("-O2",), tmp_path) == pytest.approx(300.0)
    fast = [f"{jit.RATE_MIN_KB:.1f} 1000000 -O1"] * jit.RATE_SAMPLES  # newer, much faster compiles
    with open(tmp_path / jit.COMPILE_RATE_LOG, "a") as fh:
        fh.write("\n".join(fast) + "\n")
    assert jit.compile_estimate_s(1000.0, ("-O1",), tmp_path) == pytest.approx(1000.0 * 1e-3 / jit.RATE_MIN_KB)


def test_a_compile_estimated_past_the_budget_is_not_waited_for(tmp_path, monkeypatch):
    """With a measured rate saying gcc needs far longer than the run can wait, the run goes on at
    once (the caller's virtual machine) and the compile finishes in the background, logging its
    own rate; a compile that ran is logged too."""
    monkeypatch.setenv("SLOSHPLAN_CACHE_DIR", str(tmp_path))
    (tmp_path / jit.COMPILE_RATE_LOG).write_text("100.0 100000000000 -O1\n")  # 1 s per kB
    body = "\n".join(f"double e{i}(double x) {{ return x * {i}.125 - 2; }}" for i in range(4000))
    monkeypatch.setattr(budget, "remaining_s", lambda: 20.0)  # 10 s of wait, against ~190 s estimated
    t0 = time.monotonic()
    with pytest.raises(jit.CompileTimeout, match="needs about") as exc:
        jit.keyed_library("estimated", "shape", lambda: body)
    assert time.monotonic() - t0 < 5.0 and exc.value.reason == "budget"
    monkeypatch.setattr(budget, "remaining_s", lambda: float("inf"))
    lib, hit = jit.keyed_library("estimated", "shape", lambda: body)  # waits for the detached compile
    assert hit and lib.exists()
    logged = (tmp_path / jit.COMPILE_RATE_LOG).read_text().splitlines()
    assert len(logged) == 2 and logged[1].endswith("-O1") and float(logged[1].split()[0]) > 100.0


def test_a_native_build_replaces_the_O1_library_where_it_is_allowed(tmp_path, monkeypatch):
    """build_native compiles a recorded library again with NATIVE_FLAGS into the CPU's folder and
    copies its side files; later asks for the library get the native build (the same function),
    unless SLOSHPLAN_NATIVE=0."""
    import casadi as ca

    monkeypatch.setenv("SLOSHPLAN_CACHE_DIR", str(tmp_path))
    monkeypatch.delenv(jit.NATIVE_ENV, raising=False)
    x = ca.SX.sym("x", 3)
    f = ca.Function("cube_sum", [x], [ca.sum1(x**3) + ca.sin(x[0])])
    with jit.recording() as used:
        (o1,), diag = jit.compile_functions([f], "native_case")
        jit.compile_functions([f], "native_case")  # asked for twice, recorded once
    library = tmp_path / diag["jit_library"].split("/")[-1]
    assert [e.library for e in used] == [library] and library.parent == tmp_path
    (tmp_path / f"{library.stem}.npz").write_bytes(b"bounds")  # a side file, as refine's
    assert jit.loadable_native(library) is None

    native, already = jit.build_native(used[0])
    assert not already and native == jit.native_path(library)
    assert native.parent.name == f"native-{jit.cpu_id()}" and native.exists()
    assert (native.parent / f"{library.stem}.npz").read_bytes() == b"bounds"
    assert jit.build_native(used[0]) == (native, True)

    (loaded,), diag = jit.compile_functions([f], "native_case")
    assert diag["jit_library"] == str(native) and diag["jit_cache_hit"]
    point = [0.3, -1.2, 2.0]
    assert float(loaded(point)) == pytest.approx(float(f(point)), rel=1e-14)
    assert float(o1(point)) == pytest.approx(float(f(point)), rel=1e-14)
    monkeypatch.setenv(jit.NATIVE_ENV, "0")
    assert jit.compile_functions([f], "native_case")[1]["jit_library"] == str(library)


def test_the_cpu_id_is_a_stable_short_hash():
    assert jit.cpu_id() == jit.cpu_id()
    assert len(jit.cpu_id()) == 12 and int(jit.cpu_id(), 16) >= 0


def test_a_compile_the_available_memory_cannot_hold_is_not_started(tmp_path, monkeypatch):
    """The estimate comes before anything is written or started: no build folder, no library,
    and the caller's virtual-machine fallback (a RuntimeError) takes over."""
    monkeypatch.setenv("SLOSHPLAN_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(jit, "available_memory_mb", lambda: 100.0)  # less than gcc's start-up needs
    with pytest.raises(jit.CompileRefused, match="needs about 200 MB") as exc:
        jit.compiled_library("int one(void) { return 1; }\n", "refused")
    assert exc.value.reason == "memory" and jit.not_compiled_reason(exc.value) == "memory"
    assert not list(tmp_path.glob("*.so")) and not list(tmp_path.glob("build-*"))
    assert issubclass(jit.CompileRefused, RuntimeError)


def test_c_past_the_compile_size_limit_is_not_compiled(tmp_path, monkeypatch):
    """A 66 MB problem's background gcc held 6.5 GB and a core for more than ten minutes after
    its run ended: past COMPILE_MAX_KB nothing is written or started, the virtual machine takes over."""
    monkeypatch.setenv("SLOSHPLAN_CACHE_DIR", str(tmp_path))
    assert jit.COMPILE_MAX_KB >= 20 * 1024  # the 32-container problem (19.7 MB of C) still compiles
    source = "int one(void) { return 1; }\n" + "/* padding */\n" * 200
    monkeypatch.setattr(jit, "COMPILE_MAX_KB", len(source) / 1024.0 / 2)
    with pytest.raises(jit.CompileTooLarge, match="is past the") as exc:
        jit.compiled_library(source, "too_large")
    assert exc.value.reason == "size" and jit.not_compiled_reason(exc.value) == "size"
    assert not list(tmp_path.glob("*.so")) and not list(tmp_path.glob("build-*"))
    monkeypatch.setattr(jit, "COMPILE_MAX_KB", len(source) / 1024.0 * 2)
    assert jit.compiled_library(source, "too_large")[0].exists()  # below the limit: compiled


def _hold_slot(directory, index: int, estimate_mb: float):
    import fcntl

    fh = open(directory / f"{jit.SLOT_PREFIX}{index}.lock", "a+")
    fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)  # another open file: as another process
    fh.write(f"{estimate_mb:.0f}\n")
    fh.flush()
    return fh


def test_compiles_wait_for_a_free_slot_and_count_the_memory_of_running_ones(tmp_path, monkeypatch):
    """With every slot held a compile waits within its budget, then gives up (CompileTimeout);
    with a free slot it counts the holders' estimates against the available memory."""
    monkeypatch.setenv("SLOSHPLAN_CACHE_DIR", str(tmp_path))
    source = "int two(void) { return 2; }\n"
    need = jit.compile_memory_mb(len(source) / 1024.0)
    monkeypatch.setattr(jit, "compile_slots", lambda: 1)
    busy = _hold_slot(tmp_path, 0, 500.0)
    monkeypatch.setattr(budget, "remaining_s", lambda: 0.4)  # 0.2 s of wait
    t0 = time.monotonic()
    with pytest.raises(jit.CompileTimeout, match="compile slots") as exc:
        jit.compiled_library(source, "slots")
    assert 0.15 < time.monotonic() - t0 < 5.0 and exc.value.reason == "slots"

    monkeypatch.setattr(budget, "remaining_s", lambda: float("inf"))
    monkeypatch.setattr(jit, "compile_slots", lambda: 2)
    monkeypatch.setattr(jit, "available_memory_mb", lambda: (need + 500.0) / jit.MEMORY_SHARE - 1.0)
    with pytest.raises(jit.CompileRefused, match="500 MB of the compiles running"):
        jit.compiled_library(source, "slots")
    monkeypatch.setattr(jit, "available_memory_mb", lambda: (need + 500.0) / jit.MEMORY_SHARE + 1.0)
    lib, hit = jit.compiled_library(source, "slots")
    assert not hit and lib.exists()
    busy.close()
    assert (tmp_path / f"{jit.SLOT_PREFIX}1.lock").read_text().strip() == f"{need:.0f}"


def test_a_background_compile_holds_its_slot_until_it_is_done(tmp_path, monkeypatch):
    import fcntl

    monkeypatch.setenv("SLOSHPLAN_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(jit, "compile_slots", lambda: 1)
    body = "\n".join(f"double k{i}(double x) {{ return x * {i}.5 - 3; }}" for i in range(4000))
    monkeypatch.setattr(budget, "remaining_s", lambda: 0.01)
    with pytest.raises(jit.CompileTimeout):
        jit.compiled_library(body, "slotted")
    with open(tmp_path / f"{jit.SLOT_PREFIX}0.lock", "a") as fh:
        with pytest.raises(BlockingIOError):  # the detached compiler has it
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        deadline = time.monotonic() + BACKGROUND_WAIT_S
        while time.monotonic() < deadline and not list(tmp_path.glob("slotted_*.so")):
            time.sleep(0.2)
        assert list(tmp_path.glob("slotted_*.so"))
        while time.monotonic() < deadline:  # the shell cleans up after the rename, then exits
            try:
                fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                time.sleep(0.2)
        else:
            pytest.fail("the slot stayed held after the compile")


def test_the_memory_estimate_is_above_the_measured_compiles_and_memory_is_read():
    measured_mb = {3701.0: 692.0, 19738.0: 2948.0}  # kB of C -> gcc -O1 peak RSS (MB of 2^20 bytes)
    for kb, mb in measured_mb.items():
        assert mb < jit.compile_memory_mb(kb) < 1.2 * mb
    available = jit.available_memory_mb()
    assert available is None or available > 0.0


def test_available_memory_is_the_machines_or_its_cgroups_whichever_is_less(tmp_path, monkeypatch):
    (tmp_path / "meminfo").write_text("MemTotal:  16000000 kB\nMemAvailable:  8192000 kB\n")
    monkeypatch.setattr(jit, "MEMINFO", str(tmp_path / "meminfo"))
    monkeypatch.setattr(jit, "CGROUP_DIR", str(tmp_path / "no-cgroup"))
    assert jit.available_memory_mb() == pytest.approx(8000.0)
    (tmp_path / "memory.max").write_text(f"{2 * 1024**3}\n")
    (tmp_path / "memory.current").write_text(f"{512 * 1024**2}\n")
    monkeypatch.setattr(jit, "CGROUP_DIR", str(tmp_path))
    assert jit.available_memory_mb() == pytest.approx(1536.0)
    (tmp_path / "memory.max").write_text("max\n")  # no cgroup limit
    assert jit.available_memory_mb() == pytest.approx(8000.0)
    monkeypatch.setattr(jit, "MEMINFO", str(tmp_path / "none"))
    monkeypatch.setattr(jit, "CGROUP_DIR", str(tmp_path / "none"))
    assert jit.available_memory_mb() is None


def test_a_run_the_machine_cannot_compile_for_plans_on_the_virtual_machine_and_says_why(tmp_path, monkeypatch):
    """End to end: a new shape's compile refused for memory leaves no library and no build folder,
    and the plan is still made (CasADi's virtual machine) and verified; the summary says why."""
    import yaml

    from sloshplan.pipeline.report import summary_rows
    from sloshplan.pipeline.run import run
    from sloshplan.pipeline.scene import load_scene
    from sloshplan.stages import refine, verify

    monkeypatch.setenv("SLOSHPLAN_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setenv(jit.OCP_JIT_ENV, "1")
    monkeypatch.setattr(jit, "available_memory_mb", lambda: 150.0)
    refine.clear_compiled()
    verify.clear_compiled()
    data = yaml.safe_load((Path(__file__).resolve().parent.parent / "data" / "scenes" / "semicircle.yaml").read_text())
    data["optimizer"].update({"n_intervals": 24, "jit": "on"})
    scene_file = tmp_path / "small.yaml"
    scene_file.write_text(yaml.safe_dump(data))
    result = run(load_scene(scene_file), base_dir=tmp_path, baselines=False)
    refine.clear_compiled()
    verify.clear_compiled()
    assert result.error is None and result.verification.passed
    build = result.refinement.build
    assert build["ocp_build"] == "virtual machine" and "MB are available" in build["ocp_jit_error"]
    assert "needs more memory than the machine has available" in dict(summary_rows(result))["OCP problem"]
    assert not list((tmp_path / "cache").glob("**/*.so")) and not list((tmp_path / "cache").glob("build-*"))


def test_a_cache_on_a_file_system_without_locks_still_compiles(tmp_path, monkeypatch):
    """flock failing with ENOLCK (NFS without a lock daemon): the compile goes on without the
    library's lock and without a slot, still checked for memory; no internal error."""
    import errno
    import fcntl

    def no_locks(fd, op):
        raise OSError(errno.ENOLCK, "No locks available")

    monkeypatch.setenv("SLOSHPLAN_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(fcntl, "flock", no_locks)
    lib, hit = jit.compiled_library("int three(void) { return 3; }\n", "nolocks")
    assert not hit and lib.exists()
    monkeypatch.setattr(jit, "available_memory_mb", lambda: 100.0)
    with pytest.raises(jit.CompileRefused):
        jit.compiled_library("int four(void) { return 4; }\n", "nolocks")


def test_the_wait_for_compiles_comes_from_the_environment_or_the_caller(monkeypatch):
    """SLOSHPLAN_COMPILE_WAIT_S (default COMPILE_WAIT_DEFAULT_S; 'inf' allowed), overridden inside
    `compile_wait`; anything but seconds >= 0 is bad input naming the variable."""
    monkeypatch.delenv(jit.COMPILE_WAIT_ENV, raising=False)
    assert jit.compile_wait_s() == jit.COMPILE_WAIT_DEFAULT_S
    for raw, value in (("0", 0.0), ("12.5", 12.5), (" inf ", float("inf"))):
        monkeypatch.setenv(jit.COMPILE_WAIT_ENV, raw)
        assert jit.compile_wait_s() == value
    for raw in ("abc", "-1", "nan", "-inf"):
        monkeypatch.setenv(jit.COMPILE_WAIT_ENV, raw)
        with pytest.raises(SceneError, match=jit.COMPILE_WAIT_ENV) as err:
            jit.compile_wait_s()
        assert err.value.exit_code == 2
    monkeypatch.setenv(jit.COMPILE_WAIT_ENV, "3")
    with jit.compile_wait(float("inf")):
        assert jit.compile_wait_s() == float("inf")
        with jit.compile_wait(0.0):
            assert jit.compile_wait_s() == 0.0 and jit._wait_limit_s() == 0.0
        assert jit.compile_wait_s() == float("inf")
    assert jit.compile_wait_s() == 3.0
    with pytest.raises(ValueError):
        with jit.compile_wait(-1.0):
            pass


def test_a_compile_longer_than_the_wait_goes_to_the_background_and_says_why(tmp_path, monkeypatch, caplog):
    """A run with time to spare does not wait for a compile estimated past its wait for compiles:
    CompileTimeout naming SLOSHPLAN_COMPILE_WAIT_S at once, logged as information (the expected
    first run of a shape), not as a warning; the compile finishes in the background."""
    monkeypatch.setenv("SLOSHPLAN_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv(jit.COMPILE_WAIT_ENV, "0.5")
    (tmp_path / jit.COMPILE_RATE_LOG).write_text("100.0 100000000000 -O1\n")  # 1 s per kB
    body = "\n".join(f"double w{i}(double x) {{ return x * {i}.375 - 3; }}" for i in range(400))
    t0 = time.monotonic()
    with budget.activate(budget.Budget(max_run_s=600.0)), caplog.at_level("INFO", logger=jit.__name__):
        with pytest.raises(jit.CompileTimeout, match=jit.COMPILE_WAIT_ENV) as exc:
            jit.keyed_library("waited", "shape", lambda: body)
    assert time.monotonic() - t0 < 5.0 and exc.value.reason == "wait"
    mine = [r for r in caplog.records if r.name == jit.__name__]
    assert any("in the background" in r.getMessage() and r.levelname == "INFO" for r in mine)
    assert not [r for r in mine if r.levelno >= 30]
    with jit.compile_wait(float("inf")):
        lib, hit = jit.keyed_library("waited", "shape", lambda: body)  # waits for the detached compile
    assert hit and lib.exists()


def test_after_a_background_compile_a_small_compile_of_the_same_run_still_runs(tmp_path, monkeypatch):
    """The one-background-compile rule spares a compile whose C is known and short enough to be
    waited for (the sloshing check's RK4 step); a keyed problem (C not generated yet) is refused."""
    monkeypatch.setenv("SLOSHPLAN_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv(jit.COMPILE_WAIT_ENV, "0")
    body = "\n".join(f"double v{i}(double x) {{ return x * {i}.625 + 4; }}" for i in range(4000))
    with budget.activate(budget.Budget(max_run_s=600.0)):
        with pytest.raises(jit.CompileTimeout):
            jit.keyed_library("big", "shape", lambda: body)
        with pytest.raises(RuntimeError, match="earlier compile of this run"):
            jit.keyed_library("other", "shape", lambda: "int three(void) { return 3; }\n")
        with jit.compile_wait(5.0):
            lib, hit = jit.compiled_library("int four(void) { return 4; }\n", "small")
    assert not hit and lib.exists()


SAME_PLAN_REL = 1e-3  # t_end of the virtual machine's IPOPT plan vs the compiled FATROP plan


@pytest.mark.parametrize("solver", ["fatrop", "ipopt"])
def test_a_new_shape_plans_on_the_virtual_machine_at_once_and_the_next_run_loads_its_compile(tmp_path, monkeypatch,
                                                                                            solver):
    """End to end with runs that wait for no compile: the first run of a new shape is planned and
    verified on the virtual machine while its compile goes on in the background (the summary says
    so; the problem's bounds are written for the library already). Once the library is in place
    the next run in the same process loads it instead of its virtual-machine fallback (IPOPT: the
    fallback kept in memory; FATROP: never on the virtual machine, IPOPT stood in)."""
    import yaml

    from sloshplan.pipeline.report import summary_rows
    from sloshplan.pipeline.run import run
    from sloshplan.pipeline.scene import load_scene
    from sloshplan.stages import refine, verify

    cache = tmp_path / "cache"
    monkeypatch.setenv("SLOSHPLAN_CACHE_DIR", str(cache))
    monkeypatch.setenv(jit.OCP_JIT_ENV, "1")
    monkeypatch.setenv(jit.COMPILE_WAIT_ENV, "0")
    data = yaml.safe_load((Path(__file__).resolve().parent.parent / "data" / "scenes" / "semicircle.yaml").read_text())
    data["optimizer"].update({"n_intervals": 24, "jit": "on", "solver": solver})
    scene_file = tmp_path / "small.yaml"
    scene_file.write_text(yaml.safe_dump(data))
    refine.clear_compiled()
    verify.clear_compiled()
    try:
        first = run(load_scene(scene_file), base_dir=tmp_path, baselines=False)
        assert first.error is None and first.verification.passed
        assert first.refinement.build["ocp_build"] == "virtual machine"
        assert "goes on in the background" in dict(summary_rows(first))["OCP problem"]
        assert list(cache.glob(f"sloshplan_{solver}_*.npz")), "no bounds for the library being compiled"
        deadline = time.monotonic() + BACKGROUND_WAIT_S
        while time.monotonic() < deadline and (not list(cache.glob(f"sloshplan_{solver}_*.so"))
                                               or list(cache.glob("build-*"))):
            time.sleep(0.2)
        assert list(cache.glob(f"sloshplan_{solver}_*.so")), "the background compile did not finish"
        second = run(load_scene(scene_file), base_dir=tmp_path, baselines=False)
    finally:
        refine.clear_compiled()
        verify.clear_compiled()
    assert second.error is None and second.verification.passed
    assert second.refinement.build["ocp_build"] == "loaded"
    assert second.refinement.build["ocp_shape_solver"] == solver
    assert second.refinement.law.t_end_s == pytest.approx(first.refinement.law.t_end_s, rel=SAME_PLAN_REL)


def test_waiting_for_the_compiles_of_a_cache_ends_when_no_slot_is_held(tmp_path):
    """`wait_for_compiles` returns False after its timeout while a compile holds a slot, and True
    at once when none does (the bench waits so for compiles a run left in the background)."""
    fcntl = pytest.importorskip("fcntl")
    assert jit.wait_for_compiles(0.0, tmp_path)  # no slot files at all
    held = open(tmp_path / f"{jit.SLOT_PREFIX}1.lock", "a+")
    (tmp_path / f"{jit.SLOT_PREFIX}0.lock").write_text("")
    fcntl.flock(held.fileno(), fcntl.LOCK_EX)
    t0 = time.monotonic()
    assert not jit.wait_for_compiles(0.3, tmp_path)
    assert time.monotonic() - t0 >= 0.3
    held.close()  # the compile ended
    t0 = time.monotonic()
    assert jit.wait_for_compiles(5.0, tmp_path) and time.monotonic() - t0 < 1.0


def test_every_reason_a_problem_was_not_compiled_has_its_words_in_the_run_summary():
    """report.VM_REASONS covers jit.NOT_COMPILED_REASONS one to one; an error that is not a
    NotCompiled counts as a failed compile; an unknown reason is a programming error."""
    from sloshplan.pipeline.report import VM_REASONS

    assert set(VM_REASONS) == set(jit.NOT_COMPILED_REASONS) and set(jit.DEFERRED_REASONS) < set(VM_REASONS)
    assert all(text.startswith("; ") for text in VM_REASONS.values())
    assert jit.not_compiled_reason(RuntimeError("gcc: internal compiler error")) == "failed"
    assert jit.not_compiled_reason(jit.NotCompiled("x", "no compiler")) == "no compiler"
    with pytest.raises(ValueError):
        jit.NotCompiled("x", "because")
