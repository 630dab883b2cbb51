"""A fixed-memory latency histogram: 1 µs bins, exact min and max, nearest-rank quantiles.

Every stage of a study (cyclictest's own histogram, the bench's loops, an hour-long soak)
is summarised the same way, at cyclictest's resolution (1 µs), in memory that does not
grow with the run's length.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from hil.errors import ConfigError

DEFAULT_RANGE_US = 20_000     # bins 0..19 999 µs; longer values go to the overflow count
QUANTILES = (("median", 0.5), ("p99", 0.99), ("p99.9", 0.999))


class Histogram:
    """Counts of durations in 1 µs bins [0, range_us) plus an overflow count."""

    __slots__ = ("range_us", "counts", "overflow", "n", "min_ns", "max_ns", "sum_ns")

    def __init__(self, range_us: int = DEFAULT_RANGE_US) -> None:
        if range_us <= 0:
            raise ConfigError(f"range_us must be > 0, got {range_us!r}")
        self.range_us = range_us
        self.counts = [0] * range_us
        self.overflow = 0
        self.n = 0
        self.min_ns: int | None = None
        self.max_ns: int | None = None
        self.sum_ns = 0

    def add(self, v_ns: int) -> None:
        i = v_ns // 1000 if v_ns > 0 else 0
        if i < self.range_us:
            self.counts[i] += 1
        else:
            self.overflow += 1
        self.n += 1
        self.sum_ns += v_ns
        if self.min_ns is None or v_ns < self.min_ns:
            self.min_ns = v_ns
        if self.max_ns is None or v_ns > self.max_ns:
            self.max_ns = v_ns

    def add_many(self, values_ns: Any) -> None:
        for v in np.asarray(values_ns, dtype=np.int64).tolist():
            self.add(v)

    @classmethod
    def from_counts(cls, counts_by_us: dict[int, int], *, overflow: int, min_us: int, max_us: int,
                    range_us: int = DEFAULT_RANGE_US) -> Histogram:
        """From a histogram of whole microseconds (cyclictest's), with its exact min and max."""
        h = cls(range_us)
        for us, c in counts_by_us.items():
            if c < 0 or us < 0:
                raise ValueError(f"histogram bin {us}: count {c}")
            if us < range_us:
                h.counts[us] += c
            else:
                h.overflow += c
            h.sum_ns += us * 1000 * c
        h.overflow += overflow
        h.sum_ns += max_us * 1000 * overflow
        h.n = sum(h.counts) + h.overflow
        if h.n:
            h.min_ns, h.max_ns = min_us * 1000, max_us * 1000
        return h

    def quantile_us(self, q: float) -> float:
        """Nearest rank: the lower edge of the bin holding rank ceil(q n), within [min, max]."""
        if not self.n or self.min_ns is None or self.max_ns is None:
            raise ValueError("empty histogram")
        rank = max(1, int(np.ceil(q * self.n)))
        cum = np.cumsum(self.counts)
        i = int(np.searchsorted(cum, rank))
        v = float(i) if i < self.range_us else self.max_ns / 1e3
        return min(max(v, self.min_ns / 1e3), self.max_ns / 1e3)

    def stats(self) -> dict[str, float] | None:
        """n, min, median, p99, p99.9, max in µs (None when empty), as hil.realtime.stats_us."""
        if not self.n or self.min_ns is None or self.max_ns is None:
            return None
        d: dict[str, float] = {"n": self.n, "min": self.min_ns / 1e3}
        for name, q in QUANTILES:
            d[name] = self.quantile_us(q)
        d["max"] = self.max_ns / 1e3
        d["mean"] = self.sum_ns / self.n / 1e3
        d["overflow"] = self.overflow
        return d

    def nonzero(self) -> list[tuple[int, int]]:
        """(bin lower edge µs, count) of the bins that hold samples."""
        return [(i, c) for i, c in enumerate(self.counts) if c]
