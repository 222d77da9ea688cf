"""Line-buffered output of the training commands (training/console.py)."""

from __future__ import annotations

import io
import sys

import pytest

from training.console import line_buffered_stdout


def test_a_redirected_stdout_reaches_its_file_at_every_line(monkeypatch: pytest.MonkeyPatch) -> None:
    raw = io.BytesIO()
    # What Python gives a command whose stdout is a file: block-buffered text over a binary buffer.
    redirected = io.TextIOWrapper(io.BufferedWriter(raw, buffer_size=1 << 16), encoding="utf-8")
    monkeypatch.setattr(sys, "stdout", redirected)
    print("epoch 1: before")
    assert raw.getvalue() == b""  # held back in the block buffer
    line_buffered_stdout()
    print("epoch 2: after")
    assert raw.getvalue() == b"epoch 1: before\nepoch 2: after\n"
    monkeypatch.setattr(sys, "stdout", io.StringIO())
    line_buffered_stdout()  # a captured or replaced stream is left as it is
