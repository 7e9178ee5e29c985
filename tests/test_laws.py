"""The six initial laws of thesis sec. 3.3.1: endpoints, monotonicity, rest, closed forms."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sloshplan.stages.laws import (INITIAL_LAWS, MODIFIED_TRAPEZOID_PEAK_ACCEL, REST_TO_REST,
                                   canonical_law_name, initial_law)

DURATION_S = 2.5
END_TOL = 1e-12  # s(0), s(T): exact polynomials
REST_TOL = 1e-10  # sd at the ends (the modified trapezoid's sine pieces are interpolants)
MONO_TOL = 1e-12
PEAK_REL_TOL = 1e-6
SAMPLES = np.linspace(0.0, DURATION_S, 50001)


@pytest.mark.parametrize("name", INITIAL_LAWS)
def test_law_goes_from_0_to_1_monotonically(name):
    law = initial_law(name, DURATION_S)
    assert law.t_end_s == pytest.approx(DURATION_S, abs=1e-15)
    assert abs(float(law.evaluate(0.0))) < END_TOL
    assert abs(float(law.evaluate(DURATION_S)) - 1.0) < END_TOL
    s = law.evaluate(SAMPLES)
    assert np.all(np.diff(s) >= -MONO_TOL)
    assert np.all(law.evaluate(SAMPLES, 1) >= -MONO_TOL)
    # Mean velocity is 1/T: the integral of sd over [0, T] is 1 (checks the derivative scaling).
    sd = law.evaluate(SAMPLES, 1)
    assert np.trapezoid(sd, SAMPLES) == pytest.approx(1.0, abs=1e-6)


@pytest.mark.parametrize("name", sorted(REST_TO_REST))
def test_rest_to_rest_laws_start_and_end_at_rest(name):
    law = initial_law(name, DURATION_S)
    assert abs(float(law.evaluate(0.0, 1))) < REST_TOL
    assert abs(float(law.evaluate(DURATION_S, 1))) < REST_TOL


def test_linear_law_is_not_rest_to_rest():
    law = initial_law("linear", DURATION_S)
    np.testing.assert_allclose(law.evaluate(SAMPLES, 1), 1.0 / DURATION_S, rtol=1e-14)
    assert "linear" not in REST_TO_REST


@pytest.mark.parametrize("name,peak_accel_T2", [("triangular", 4.0), ("cubic", 6.0),
                                                ("poly5", 10.0 / math.sqrt(3.0)),
                                                ("poly7", 84.0 * math.sqrt(5.0) / 25.0)])
def test_peak_acceleration_closed_forms(name, peak_accel_T2):
    law = initial_law(name, DURATION_S)
    peak = np.max(np.abs(law.evaluate(SAMPLES, 2))) * DURATION_S**2
    assert peak == pytest.approx(peak_accel_T2, rel=1e-5)


def test_modified_trapezoid_peak_acceleration_and_velocity():
    law = initial_law("modified_trapezoid", DURATION_S)
    sdd = law.evaluate(SAMPLES, 2)
    # A = 8 pi / (pi + 2) / T^2 (= 4.888 h / T^2), held on [T/8, 3T/8].
    assert MODIFIED_TRAPEZOID_PEAK_ACCEL == pytest.approx(4.888, abs=5e-4)
    assert np.max(sdd) * DURATION_S**2 == pytest.approx(MODIFIED_TRAPEZOID_PEAK_ACCEL, rel=PEAK_REL_TOL)
    assert np.min(sdd) * DURATION_S**2 == pytest.approx(-MODIFIED_TRAPEZOID_PEAK_ACCEL, rel=PEAK_REL_TOL)
    plateau = SAMPLES[(SAMPLES > DURATION_S / 8 + 1e-6) & (SAMPLES < 3 * DURATION_S / 8 - 1e-6)]
    np.testing.assert_allclose(law.evaluate(plateau, 2) * DURATION_S**2, MODIFIED_TRAPEZOID_PEAK_ACCEL,
                               rtol=1e-12)
    # Peak velocity 2 / T at T/2; acceleration starts and ends at zero (sine ramps).
    assert float(law.evaluate(DURATION_S / 2, 1)) * DURATION_S == pytest.approx(2.0, rel=1e-9)
    assert abs(float(law.evaluate(0.0, 2))) < 1e-8 and abs(float(law.evaluate(DURATION_S, 2))) < 1e-8
    # Odd symmetry about T/2: s(T - t) = 1 - s(t).
    np.testing.assert_allclose(law.evaluate(DURATION_S - SAMPLES), 1.0 - law.evaluate(SAMPLES), atol=1e-12)


def test_scaling_with_duration():
    a, b = initial_law("poly7", 1.0), initial_law("poly7", 4.0)
    tau = np.linspace(0, 1, 101)
    np.testing.assert_allclose(b.evaluate(4.0 * tau), a.evaluate(tau), atol=1e-14)
    np.testing.assert_allclose(b.evaluate(4.0 * tau, 2) * 16.0, a.evaluate(tau, 2), atol=1e-11)


def test_names_and_errors():
    assert len(INITIAL_LAWS) == 6
    assert canonical_law_name("Trapezoidal") == "modified_trapezoid"
    assert canonical_law_name("Poly 5") == "poly5"
    with pytest.raises(ValueError, match="unknown initial law"):
        initial_law("bang-bang", 1.0)
    with pytest.raises(ValueError, match="duration_s"):
        initial_law("cubic", 0.0)
