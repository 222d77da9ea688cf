"""Preallocated timing samples: the tick's, the agent's, the perception thread's (no allocation per tick)."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt


class TimingRing:
    """Preallocated samples of one timing figure, seconds (no allocation per tick)."""

    def __init__(self, capacity: int = 1 << 16) -> None:
        self._data = np.zeros(capacity)
        self._n = 0

    def add(self, value: float) -> None:
        self._data[self._n % self._data.shape[0]] = value
        self._n += 1

    def values(self) -> npt.NDArray[np.float64]:
        return self._data[: min(self._n, self._data.shape[0])]

    def recent_percentile_ms(self, n: int, q: float) -> float:
        """The ``q``-th percentile of the newest ``n`` samples, ms (-1 before the first sample)."""
        size = self._data.shape[0]
        k = min(n, self._n, size)
        if k == 0:
            return -1.0
        end = self._n % size
        # The newest k samples end just before the write index; they wrap round the end of the buffer.
        idx = np.arange(end - k, end) % size
        return float(np.percentile(self._data[idx], q) * 1e3)

    def summary_ms(self) -> dict[str, float]:
        v = self.values() * 1e3
        if v.size == 0:
            return {"n": 0}
        return {
            "n": int(v.size),
            "p50": float(np.percentile(v, 50)),
            "p99": float(np.percentile(v, 99)),
            "max": float(v.max()),
            "mean": float(v.mean()),
        }
