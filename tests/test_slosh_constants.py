"""Check values of ../shared/MODEL.md sec. 1 and the reference README."""

import math

import pytest

from sloshplan.stages.slosh import container_constants

REL_4_DIGITS = 5e-5
MATRIX_XI_ROUNDING_REL = 1e-5


@pytest.mark.parametrize(
    "radius_m, fill_m, omega, zeta, mass_ratio",
    [(0.049, 0.080, 19.152, 0.00514, 0.2770), (0.035, 0.040, 22.382, 0.00691, 0.3860)],
)
def test_model_md_check_values(radius_m, fill_m, omega, zeta, mass_ratio):
    c = container_constants(radius_m, fill_m)
    assert c.omega_rad_s == pytest.approx(omega, rel=REL_4_DIGITS, abs=5e-4)
    assert c.zeta == pytest.approx(zeta, abs=5e-6)
    assert c.mass_ratio == pytest.approx(mass_ratio, abs=5e-5)


def test_matrix_arc_constants():
    c = container_constants(0.035, 0.049, density_kg_m3=998.2071, viscosity_pa_s=0.001)
    assert c.omega_rad_s == pytest.approx(22.5862, abs=5e-4)
    assert c.zeta == pytest.approx(0.0067240, abs=5e-7)
    assert c.mass_ratio == pytest.approx(0.320928, abs=5e-6)
    # MATRIX rounds xi to 1.8412; 4e-6 relative difference.
    assert c.gain_nl == pytest.approx(1.523098, rel=MATRIX_XI_ROUNDING_REL)
    assert c.frequency_hz == pytest.approx(c.omega_rad_s / (2 * math.pi))


def test_a_container_hundreds_of_radii_deep_has_finite_constants():
    """Past a depth xi h / R of HYPERBOLIC_OVERFLOW the bottom's damping term (0.318 / sinh) is
    taken as 0 instead of overflowing; below it nothing changed, and the two sides meet."""
    from sloshplan.stages.slosh import HYPERBOLIC_OVERFLOW, XI_11

    deep = container_constants(1e-3, 2.0)  # xi h / R = 3682
    assert all(math.isfinite(v) for v in (deep.omega_rad_s, deep.zeta, deep.mass_ratio))
    r = 0.01
    below = container_constants(r, HYPERBOLIC_OVERFLOW * r / XI_11 * (1 - 1e-12))
    above = container_constants(r, HYPERBOLIC_OVERFLOW * r / XI_11 * (1 + 1e-12))
    assert above.zeta == pytest.approx(below.zeta, rel=1e-12)
