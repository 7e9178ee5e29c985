"""The thesis' initial-guess sweep on the batch runner: local processes and Dask give the same plans."""

from __future__ import annotations

import pytest

from sloshplan.pipeline import batch

T_END_TOL_S = 1e-6
"""The same deterministic solve on either runner: t_end agrees to this (s)."""
LAWS = ("cubic", "linear")


def test_sweep_on_local_processes_and_on_a_dask_local_cluster_agree():
    pytest.importorskip("distributed")
    local = batch.run_sweep(n_sets=1, laws=LAWS, workers=2, progress=False)
    dask = batch.run_sweep(n_sets=1, laws=LAWS, workers=2, progress=False, scheduler="local")
    assert dask["executor"] == "dask" and dask["scheduler"] == "local"
    assert local["failed_jobs"] == dask["failed_jobs"] == 0 and local["complete_sets"] == dask["complete_sets"] == 1
    for law in LAWS:
        assert local["totals_s"][law] > 0
        assert dask["totals_s"][law] == pytest.approx(local["totals_s"][law], abs=T_END_TOL_S)
