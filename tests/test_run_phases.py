"""The timing line of ``damage-inspect run`` (ros.run_suite.RunPhases)."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from damage_inspection.ros import run_suite
from damage_inspection.ros.run_suite import RunPhases


def test_phases_are_measured_from_the_markers_and_the_report(
        monkeypatch: pytest.MonkeyPatch) -> None:
    clock = iter([10.0, 12.5, 20.0, 20.75, 21.0])
    monkeypatch.setattr(run_suite.time, "monotonic", lambda: next(clock))
    phases = RunPhases(run_suite.time.monotonic())  # launched at 10.0
    phases.status(SimpleNamespace(scan_id="a", state=0))  # STARTED at 12.5
    phases.status(SimpleNamespace(scan_id="a", state=1))  # COMPLETED at 20.0
    phases.report("a")  # 20.75
    phases.report("a")  # a second report of the scan does not move the first
    assert phases.line("a") == ("timing: nodes up and replay begun 2.50 s after launch, "
                                "replay 7.50 s, report 8.25 s after the replay began, "
                                "0.75 s after it ended")


def test_what_was_not_seen_is_left_out() -> None:
    phases = RunPhases(0.0)
    assert phases.line("a") == "timing: no scan marker seen"
    phases.reported["a"] = 3.0
    phases.ended["a"] = 2.0
    assert phases.line("a") == "timing: report 1.00 s after the replay ended"
