"""Tests of damage_inspection.core.progress: a bar on a terminal, plain lines elsewhere."""

from __future__ import annotations

import io

from damage_inspection.core.progress import ProgressPrinter


def test_off_a_terminal_every_line_is_printed_as_it_is() -> None:
    out = io.StringIO()
    progress = ProgressPrinter(out, interactive=False)
    for k in range(1, 4):
        progress(f"evaluate {k}/3 scans")
    progress("epoch 1 loss 0.2")
    assert out.getvalue().splitlines() == ["evaluate 1/3 scans", "evaluate 2/3 scans",
                                           "evaluate 3/3 scans", "epoch 1 loss 0.2"]


def test_on_a_terminal_a_count_redraws_one_line_with_a_bar_and_ends_it() -> None:
    out = io.StringIO()
    progress = ProgressPrinter(out, interactive=True)
    for k in range(1, 5):
        progress(f"data {k}/4 scans, 3 s")
    text = out.getvalue()
    assert text.count("\r") == 4 and text.endswith("\n") and text.count("\n") == 1
    last = text.rsplit("\r", 1)[1]
    assert last.startswith("data 4/4 [" + "#" * 24 + "] 100 %")
    half = text.split("\r")[2]
    assert "[" + "#" * 12 + "." * 12 + "]  50 %" in half and "left" in half
    progress("done: 4 scans")  # a line without a count is printed on a line of its own
    assert out.getvalue().endswith("\ndone: 4 scans\n")


def test_a_line_between_counts_does_not_run_into_the_bar() -> None:
    out = io.StringIO()
    progress = ProgressPrinter(out, interactive=True)
    progress("evaluate 1/5 scans")
    progress("warning: a scan had no cylinder")
    assert "\nwarning: a scan had no cylinder\n" in out.getvalue()
