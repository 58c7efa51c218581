"""Progress: tqdm on a terminal, periodic log lines (done / total, rate, ETA) elsewhere."""

from __future__ import annotations

import logging

from tqdm import tqdm

from sgformer_hloc.progress import LogProgress, progress


def test_log_lines_when_not_a_terminal(caplog, monkeypatch):
    monkeypatch.setenv("SGFORMER_PROGRESS_INTERVAL", "0")
    with caplog.at_level(logging.INFO, logger="sgformer_hloc.progress"):
        out = list(progress(range(4), desc="work", unit="pair", interactive=False))
    assert out == [0, 1, 2, 3]
    lines = [r.getMessage() for r in caplog.records if r.name == "sgformer_hloc.progress"]
    assert lines[0].startswith("work: 1/4 pair (25%)") and "ETA" in lines[0]
    assert lines[-1].startswith("work: 4/4 pair (100%)") and "elapsed" in lines[-1]


def test_manual_updates_postfix_and_interval(caplog):
    bar = progress(total=100, initial=10, desc="train", unit="step", interactive=False)
    assert isinstance(bar, LogProgress)
    bar.interval = 3600.0  # nothing before the interval ...
    with caplog.at_level(logging.INFO, logger="sgformer_hloc.progress"):
        for _ in range(5):
            bar.update(1)
            bar.set_postfix(loss="0.500")
        assert not caplog.records
        bar.close()  # ... and one line at the end
    assert caplog.records[-1].getMessage().startswith("train: 15/100 step (15%)")
    assert "loss=0.500" in caplog.records[-1].getMessage()


def test_tqdm_on_a_terminal():
    bar = progress(range(3), desc="x", interactive=True, disable=True)
    assert isinstance(bar, tqdm)
    assert list(bar) == [0, 1, 2]
