"""The verification stage: RK4 fast path against the adaptive reference, peaks, limits, envelope."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.interpolate import PPoly

from sloshplan.stages import slosh
from sloshplan.stages.artifacts import GeometricPath, PathMotion, SloshLimits, TimeLaw, TrayLayout
from sloshplan.stages.motion import SampledMotion
from sloshplan.stages.verify import ENVELOPE, refined_peak, simulate, verify

RK4_VS_ADAPTIVE_PEAK_M = 1e-6
"""Peak heights of the two integrators agree to 1e-3 mm (measured: about 1e-12 m at 2 kHz)."""
ERROR_ESTIMATE_FACTOR = 3.0
PARABOLA_PEAK_REL = 1e-4
SPLINE_ACCEL_REL = 1e-3
"""100 Hz samples of a C3 path (degree-4 B-spline): acceleration error relative to its peak."""
SPLINE_POS_M = 1e-7

C_ROW = slosh.container_constants(0.035, 0.040)

# The thesis' Path 1 (MATRIX 'arc', ../shared/reference/README.md sec. 1): clamped degree-4 B-spline.
PATH1_CONTROL_POINTS_M = np.array([
    [0.150800, 0.309971, 0.455164, 0.570504, 0.644680, 0.670415, 0.645185, 0.571466, 0.456487, 0.311525, 0.150800],
    [-0.600000, -0.571156, -0.486296, -0.353739, -0.186487, -0.000943, 0.184692, 0.352213, 0.485188, 0.570576, 0.600000],
    [1.217600, 1.309497, 1.393324, 1.459916, 1.502742, 1.517600, 1.503033, 1.460471, 1.394088, 1.310395, 1.217600],
]).T


def path1(theta_end_rad: float = math.pi, theta_start_rad: float = 0.0) -> GeometricPath:
    deg, n = 4, PATH1_CONTROL_POINTS_M.shape[0]
    knots = np.r_[np.zeros(deg + 1), np.linspace(0.0, 1.0, n - deg + 1)[1:-1], np.ones(deg + 1)]
    return GeometricPath(knots, PATH1_CONTROL_POINTS_M, deg, theta_start_rad, theta_end_rad)


def smooth_law(t_end_s: float) -> TimeLaw:
    powers = np.arange(5, -1, -1)
    c = np.array([6.0, -15.0, 10.0, 0.0, 0.0, 0.0]) / t_end_s**powers
    return TimeLaw.from_ppoly(PPoly(c[:, None], np.array([0.0, t_end_s])), source="test:smoothstep")


@pytest.fixture(scope="module")
def motion() -> PathMotion:
    return PathMotion(path1(), smooth_law(2.0))


def test_rk4_and_adaptive_reference_agree(motion):
    tray = TrayLayout.row(4, 0.09)
    limits = SloshLimits(0.015)
    fast = verify(motion, tray, C_ROW, limits, rest_s=1.5)
    ref = verify(motion, tray, C_ROW, limits, rest_s=1.5, integrator="adaptive")
    assert fast.diagnostics["integrator"] == "rk4" and ref.diagnostics["integrator"] == "adaptive"
    assert fast.eta_max_m > 2e-3  # a real excitation, not a trivial agreement
    for a, b in zip(fast.containers, ref.containers):
        assert a.eta_max_m == pytest.approx(b.eta_max_m, abs=RK4_VS_ADAPTIVE_PEAK_M)
        assert a.eta_residual_max_m == pytest.approx(b.eta_residual_max_m, abs=RK4_VS_ADAPTIVE_PEAK_M)
    assert np.max(np.abs(fast.eta_m - ref.eta_m)) <= RK4_VS_ADAPTIVE_PEAK_M


def test_step_doubling_estimate_tracks_the_actual_integration_error(motion):
    """At a deliberately coarse 200 Hz the estimate is within a factor 3 of the true error."""
    tray = TrayLayout.row(2, 0.09)
    fast = verify(motion, tray, C_ROW, SloshLimits(0.015), rest_s=1.0, sample_hz=200.0)
    ref = verify(motion, tray, C_ROW, SloshLimits(0.015), rest_s=1.0, sample_hz=200.0, integrator="adaptive")
    actual = max(max(abs(a.eta_max_m - b.eta_max_m), abs(a.eta_residual_max_m - b.eta_residual_max_m))
                 for a, b in zip(fast.containers, ref.containers))
    estimate = fast.diagnostics["error_estimate_m"]
    assert actual / ERROR_ESTIMATE_FACTOR <= estimate <= actual * ERROR_ESTIMATE_FACTOR


def test_parabola_refinement_finds_the_peak_between_samples():
    dt, omega, t0 = 0.01, 19.0, 0.1234567
    t = np.arange(0.0, 0.5, dt)
    y = np.cos(omega * (t - t0))
    raw = float(np.max(y))
    peak, t_peak = refined_peak(t, y, np.ones_like(t, dtype=bool))
    assert 1.0 - raw > 1e-3  # the samples miss the crest
    assert peak == pytest.approx(1.0, rel=PARABOLA_PEAK_REL)
    assert t_peak == pytest.approx(t0, abs=1e-4)
    # A window that ends on the rising flank keeps the sample there (no vertex outside).
    window = t <= 0.11
    peak_w, t_w = refined_peak(t, y, window)
    assert peak_w == pytest.approx(y[window][-1]) and t_w == pytest.approx(0.11)


def test_peaks_windows_and_pass_fail(motion):
    tray = TrayLayout.row(3, 0.09)
    v = verify(motion, tray, C_ROW, SloshLimits(0.015))
    t_end = motion.t_end_s
    assert v.t_s[-1] >= t_end + 3.0 - 1e-12
    assert 1.0 / (v.t_s[1] - v.t_s[0]) == pytest.approx(2000.0)
    during = v.t_s <= t_end
    for c in v.containers:
        assert 0.0 <= c.t_peak_s <= t_end < c.t_residual_peak_s
        assert c.eta_max_m >= np.max(v.eta_m[during, c.index]) - 1e-15
        assert c.eta_max_m <= np.max(v.eta_m[during, c.index]) * (1 + 1e-5)
        assert c.eta_residual_max_m >= np.max(v.eta_m[~during, c.index]) - 1e-15
    assert v.passed == all(c.passed for c in v.containers)
    # Limits just above and below the computed peaks flip the verdict.
    tight = verify(motion, tray, C_ROW, SloshLimits(0.999 * v.eta_max_m, residual_ratio=1.0))
    loose = verify(motion, tray, C_ROW, SloshLimits(1.001 * max(v.eta_max_m, v.eta_residual_max_m), residual_ratio=1.0))
    assert not tight.passed and loose.passed
    worst = max(v.containers, key=lambda c: c.eta_max_m)
    assert not next(c for c in tight.containers if c.index == worst.index).passed
    for key in ("wall_s", "integrator", "steps", "error_estimate_m"):
        assert key in v.diagnostics


def test_envelope_bounds_nl_and_lp(motion):
    tray = TrayLayout.row(2, 0.09)
    limits = SloshLimits(0.015)
    env = verify(motion, tray, C_ROW, limits, model=ENVELOPE)
    nl = verify(motion, tray, C_ROW, limits, model="NL")
    lp = verify(motion, tray, C_ROW, limits, model="Lp")
    assert env.model == ENVELOPE and list(env.diagnostics["envelope_of"]) == ["NL", "Lp"]
    assert np.all(env.eta_m >= nl.eta_m) and np.all(env.eta_m >= lp.eta_m)
    assert np.array_equal(env.eta_m, np.maximum(nl.eta_m, lp.eta_m))
    assert env.eta_max_m >= max(nl.eta_max_m, lp.eta_max_m)


def test_vd_models_start_with_the_liquid_at_the_tray_yaw():
    motion = PathMotion(path1(theta_start_rad=0.7, theta_end_rad=2.0), smooth_law(2.0))
    sim = simulate(motion, TrayLayout.row(2, 0.09), C_ROW, model="NLvd", rest_s=0.5, error_estimate=False)
    assert np.allclose(sim.states[0, :, 4], 0.7) and np.allclose(sim.states[0, :, 5], 0.0)
    # The liquid spins up with the viscous time constant R^2/(nu ln 100) (about 266 s): it lags far behind.
    assert 0.0 < sim.states[-1, 0, 4] - 0.7 < 0.05 * (2.0 - 0.7)


def test_unknown_model_or_integrator(motion):
    with pytest.raises(ValueError, match="NLvd"):
        simulate(motion, TrayLayout.row(1, 0.0), C_ROW, model="XL")
    with pytest.raises(ValueError, match="adaptive"):
        simulate(motion, TrayLayout.row(1, 0.0), C_ROW, integrator="euler")


def test_sampled_motion_reproduces_an_analytic_motion(motion):
    t = np.arange(0.0, motion.t_end_s + 1e-9, 0.01)
    st = motion.state(t)
    sampled = SampledMotion(t_s=t, r_m=st.r_m, theta_rad=st.theta_rad)
    fine = np.linspace(0.0, motion.t_end_s, 3001)
    a, b = motion.state(fine), sampled.state(fine)
    assert np.max(np.abs(a.r_m - b.r_m)) <= SPLINE_POS_M
    assert np.max(np.abs(a.rdd_m_s2 - b.rdd_m_s2)) <= SPLINE_ACCEL_REL * np.max(np.abs(a.rdd_m_s2))
    assert np.max(np.abs(a.thdd_rad_s2 - b.thdd_rad_s2)) <= SPLINE_ACCEL_REL * np.max(np.abs(a.thdd_rad_s2))
    after = sampled.state(np.array([motion.t_end_s + 0.5, -0.5]))
    assert np.allclose(after.r_m[0], st.r_m[-1]) and np.allclose(after.r_m[1], st.r_m[0])
    assert np.all(after.rd_m_s == 0.0) and np.all(after.rdd_m_s2 == 0.0) and np.all(after.thd_rad_s == 0.0)
    assert sampled.t_end_s == pytest.approx(motion.t_end_s)


def test_jit_and_virtual_machine_agree(motion, monkeypatch):
    """The compiled RK4 step (SLOSHPLAN_CASADI_JIT=1, needs gcc) gives the VM's numbers."""
    import shutil

    from sloshplan.stages import verify as verify_module

    if shutil.which(verify_module.JIT_COMPILER) is None:
        pytest.skip("no C compiler for CasADi's JIT")
    tray = TrayLayout.row(2, 0.09)
    monkeypatch.setenv(verify_module.JIT_ENV, "0")
    vm = simulate(motion, tray, C_ROW, model="NL", rest_s=0.5)
    monkeypatch.setenv(verify_module.JIT_ENV, "1")
    jit = simulate(motion, tray, C_ROW, model="NL", rest_s=0.5)
    assert vm.diagnostics["jit"] is False and jit.diagnostics["jit"] is True
    assert np.max(np.abs(vm.eta_m - jit.eta_m)) <= 1e-12


def test_a_kept_compiled_check_is_compiled_whatever_its_length(motion, monkeypatch):
    """`keep_compiled` (what a Planner asks for): a short check of those containers runs the
    compiled step, with the virtual machine's numbers; other checks still decide by length."""
    import shutil

    from sloshplan.stages import verify as verify_module

    if shutil.which(verify_module.JIT_COMPILER) is None:
        pytest.skip("no C compiler")
    tray = TrayLayout.row(3, 0.09)
    monkeypatch.setenv(verify_module.JIT_ENV, "auto")
    monkeypatch.setattr(verify_module, "_KEPT_COMPILED", set())
    short = {"rest_s": 0.5, "sample_hz": 500.0}  # 3 x 1250 steps: below JIT_MIN_CONTAINER_STEPS
    assert 3 * 1250 < verify_module.JIT_MIN_CONTAINER_STEPS
    vm = simulate(motion, tray, C_ROW, model="NL", **short)
    assert vm.diagnostics["jit"] is False
    assert verify_module.keep_compiled("NL", C_ROW, tray.count)
    kept = simulate(motion, tray, C_ROW, model="NL", **short)
    assert kept.diagnostics["jit"] is True
    assert np.max(np.abs(vm.eta_m - kept.eta_m)) <= 1e-12
    assert simulate(motion, TrayLayout.row(2, 0.09), C_ROW, model="NL", **short).diagnostics["jit"] is False
    monkeypatch.setenv(verify_module.JIT_ENV, "0")
    assert not verify_module.keep_compiled("NL", C_ROW, tray.count)


CHUNKED_VS_STEPWISE_ABS = 1e-14
"""The in-place chunked RK4 against the step function called step by step (the same arithmetic)."""


def test_chunked_in_place_rk4_matches_the_step_function_step_by_step(motion, monkeypatch):
    """Across chunk boundaries and the padded last chunk (7-step chunks, 20 steps), the states
    written in place by the chunk function are the step function's, one call per step."""
    from sloshplan.stages import verify as verify_module

    n, steps, h = 2, 20, 0.01
    monkeypatch.setattr(verify_module, "RK4_CHUNK_STEPS", 7)
    offsets = np.asarray(TrayLayout.row(n, 0.09).offsets_m, dtype=float)
    nodes, _ = verify_module._model_inputs(motion, offsets, np.arange(2 * steps + 1) * (0.5 * h) + 0.6)
    x0 = np.linspace(-1e-3, 1e-3, 4 * n)  # a state away from rest
    chunked = verify_module._integrate_rk4("NL", C_ROW, n, x0, nodes, h)
    step = verify_module.rk4_step_function("NL", C_ROW, n)
    x = x0
    for k in range(steps):
        uu = np.concatenate([nodes[:, 2 * k], nodes[:, 2 * k + 1], nodes[:, 2 * k + 2]])
        x = np.asarray(step(x, uu, h)).ravel()
        assert np.max(np.abs(chunked[k + 1] - x)) <= CHUNKED_VS_STEPWISE_ABS
    assert chunked.shape == (steps + 1, x0.size) and np.array_equal(chunked[0], x0)
    assert np.max(np.abs(chunked[-1] - x0)) > 1e-4  # the states moved: not a trivial agreement


class _KeepsTurning:
    """A yaw that keeps turning after its t_end (outside the TrayMotion promise)."""

    t_end_s = 0.5

    def state(self, t_s):
        from sloshplan.stages.artifacts import TrayState

        t = np.asarray(t_s, dtype=float)
        z3 = np.zeros((t.size, 3))
        return TrayState(t, z3, z3, z3, 0.3 * t, np.full(t.size, 0.3), np.zeros(t.size))


def test_model_inputs_after_the_motion_are_those_of_every_time(motion):
    """The check's inputs hold one column for the rest after t_end; they are bit for bit those of
    evaluating every time, for a path law, a sampled motion, and a motion that keeps moving after
    its t_end (which the shortcut must notice)."""
    from sloshplan.stages import verify as verify_module

    t = np.arange(0.0, motion.t_end_s + 1.0, 0.25e-3)
    st = motion.state(np.arange(0.0, motion.t_end_s + 1e-9, 0.01))
    sampled = SampledMotion(t_s=np.arange(0.0, motion.t_end_s + 1e-9, 0.01), r_m=st.r_m, theta_rad=st.theta_rad)
    offsets = np.asarray(TrayLayout.row(3, 0.09).offsets_m, dtype=float)
    for m in (motion, sampled, _KeepsTurning()):
        u, thd = verify_module._model_inputs(m, offsets, t)
        u_all, thd_all = verify_module._inputs_at(m, offsets, t)
        assert np.array_equal(u, u_all) and np.array_equal(thd, thd_all)
        assert u.shape == (2 * 3 + 4, t.size)
    moving = np.abs(verify_module._model_inputs(motion, offsets, t)[0][0])
    assert moving[t <= motion.t_end_s].max() > 0.1 and moving[t > motion.t_end_s].max() == 0.0
