"""The progress line: sparse in a log or pipe, and honest before anything is measured."""

from __future__ import annotations

import io

from simworld.progress import ProgressLine


def test_the_first_line_says_no_estimate_yet_instead_of_nan():
    stream = io.StringIO()
    line = ProgressLine("sim fig2", stream=stream)
    line(0, 100, {"spread": 1.0, "coef_rmse": None})
    text = stream.getvalue()
    assert "nan" not in text.lower()
    assert "eta    --" in text and "spread 1" in text and "coef_rmse" not in text


def test_a_pipe_gets_one_line_per_tenth_and_the_last_one():
    stream = io.StringIO()
    line = ProgressLine("sim fig2", stream=stream)
    for step in range(101):
        line(step, 100, {"spread": 0.5})
    lines = stream.getvalue().splitlines()
    assert 10 <= len(lines) <= 12
    assert lines[-1].startswith("sim fig2 [####################] 100/100")
