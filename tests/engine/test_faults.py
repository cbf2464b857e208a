"""A short fault campaign in the suite (the full one: ``python -m tests.engine.fault_campaign``)."""

from __future__ import annotations

from tests.engine.fault_campaign import campaign


def test_runs_killed_at_random_moments_and_inside_writes_resume_to_the_clean_result(tmp_path):
    """Three SIGKILLs of the built-in scene's render + ingest (8 views at 320x240, 18 tasks):
    a random moment, the instant a result is being written, a random moment again; each
    resumed run equals the clean run, gc empties tmp/ and every result reads back."""
    lines = []
    small = ["~sfm", "dataset.n_views=8", "dataset.width=320", "dataset.height=240"]
    trials, _ = campaign(small, 3, tmp_path, seed=1, echo=lines.append)
    print("\n".join(lines))
    assert [t.equal for t in trials] == [True] * 3, [t.detail for t in trials]
    writes = [t for t in trials if t.mode == "write"]
    assert writes and all(t.killed_at_s is not None and t.partial_writes for t in writes)
