"""The training commands' console side (training/console.py): line-buffered output, argument types."""

from __future__ import annotations

import argparse
import io
import re
import sys

import pytest

from training.console import line_buffered_stdout, positive_int
from training.evaluation.harness import main as evaluation_main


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


@pytest.mark.parametrize("text", ["0", "-2", "two", "1.5"])
def test_worker_counts_below_one_or_not_whole_are_refused_with_the_value(text: str) -> None:
    with pytest.raises(argparse.ArgumentTypeError, match=re.escape(text)):
        positive_int(text)
    assert positive_int("3") == 3


def test_the_evaluation_cli_refuses_zero_workers(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        evaluation_main(["--policy", "expert", "--out", "unused", "--workers", "0"])
    assert "--workers" in capsys.readouterr().err
