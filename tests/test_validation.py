"""The thesis models against the measured runs of data/validation (report: docs/VALIDATION.md).

Asserts facts that could fail, not the numbers of the table: the NL peak is within 35 % of the
measured one on every run, the envelope bounds NL and L_p, the time alignment stays inside its
search range and correlates, the two integrators agree on a real (sampled) motion.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # bench/ is a folder of the repository, not an installed package
    sys.path.insert(0, str(ROOT))

from bench import validation_report as vr  # noqa: E402
from sloshplan.stages import slosh  # noqa: E402
from sloshplan.stages.artifacts import SloshLimits, TrayLayout  # noqa: E402
from sloshplan.stages.motion import read_motion_csv  # noqa: E402
from sloshplan.stages.verify import ENVELOPE, verify  # noqa: E402

NL_PEAK_REL = 0.35
MIN_CORRELATION = 0.85
RMS_REL = 0.25
RK4_VS_ADAPTIVE_PEAK_M = 1e-6
RUN_COUNT = 9


@pytest.fixture(scope="module")
def results():
    return vr.validation_table()


def test_all_runs_are_there(results):
    assert len(results) == RUN_COUNT
    assert {r.motion for r in results} == {"LE", "RD", "TRD"}
    for r in results:
        assert 0.015 < r.measured_peak_m < 0.040  # README: sloshing peaks of 19-30 mm


def test_nl_peak_within_35_percent_of_the_measured_one(results):
    for r in results:
        assert abs(r.ratio("NL") - 1.0) <= NL_PEAK_REL, r.name


def test_envelope_bounds_both_models(results):
    for r in results:
        env, nl, lp = (r.modes[m] for m in (ENVELOPE, "NL", "Lp"))
        assert env.peak_m >= nl.peak_m and env.peak_m >= lp.peak_m
        assert env.peak_m == pytest.approx(max(nl.peak_m, lp.peak_m), abs=1e-15)
    summary = vr.summary(results)
    assert summary[ENVELOPE]["worst_shortfall"] <= summary["NL"]["worst_shortfall"]
    assert summary[ENVELOPE]["runs_below_measured"] <= summary["NL"]["runs_below_measured"]


def test_alignment_is_inside_the_search_and_correlates(results):
    for r in results:
        for m in r.modes.values():
            assert abs(m.shift_s) <= vr.ALIGN_SEARCH_S + 1e-9
            assert m.correlation >= MIN_CORRELATION, (r.name, m.mode)
            assert m.rms_error_m < RMS_REL * r.measured_peak_m
        assert 0.0 <= r.modes["NL"].t_peak_s <= r.t_end_s + vr.COMPARE_AFTER_S
        assert -vr.ALIGN_SEARCH_S <= r.t_measured_peak_s <= r.t_end_s + vr.COMPARE_AFTER_S


def test_report_renders_every_run(results):
    text = vr.render(results)
    for r in results:
        assert f"| {r.name} |" in text
    assert "worst shortfall" in text


def test_rk4_and_adaptive_agree_on_a_measured_motion():
    motion = read_motion_csv(vr.data_dir() / "TRD_2D_0.3m_2.2s_270deg.commanded.csv")
    c = slosh.container_constants(0.049, 0.080)
    tray = TrayLayout(np.zeros((1, 2)))
    limits = SloshLimits(0.015)
    fast = verify(motion, tray, c, limits, rest_s=3.0)
    ref = verify(motion, tray, c, limits, rest_s=3.0, integrator="adaptive")
    assert fast.eta_max_m > 0.01
    assert fast.eta_max_m == pytest.approx(ref.eta_max_m, abs=RK4_VS_ADAPTIVE_PEAK_M)
    assert fast.eta_residual_max_m == pytest.approx(ref.eta_residual_max_m, abs=RK4_VS_ADAPTIVE_PEAK_M)
