"""A batch job function for tests/test_batch.py: kills its worker process on scenes named 'crash*'
(a stand-in for a crash in a native library or the OOM killer), else answers without planning."""

from __future__ import annotations

import os

from sloshplan.pipeline.scene_batch import PLANNED, make_row


def crash_or_answer(job):
    if job.name.startswith("crash"):
        os._exit(1)
    return {"row": make_row(job.name, job.file, PLANNED, 0, t_end_s=1.0, wall_s=0.0),
            "files": {"report.json": b"{}"}}


def hang_or_answer(job):
    """Scenes named 'hang*' never return (a stand-in for a native library stuck in a loop)."""
    if job.name.startswith("hang"):
        import time

        time.sleep(3600)
    return crash_or_answer(job)
