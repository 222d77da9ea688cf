"""Makes ``benchmarks`` importable however pytest is started (``pytest`` alone puts no root on sys.path).

The fuzz tests share their harnesses with the long run, ``benchmarks/fuzz_targets.py``.
"""

from __future__ import annotations

import sys
from pathlib import Path

_ROOT = str(Path(__file__).resolve().parents[2])
if _ROOT not in sys.path:
    sys.path.insert(0, _ROOT)
