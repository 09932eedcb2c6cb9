"""The loop's sample ring: the last samples of the run schema, written by the loop, read by everyone else.

The loop writes one row of `umm_engine.sim.run.SIGNALS` per tick; telemetry, the recorder and the console copy
rows out by sequence number, without a lock: `seq` is published after its row is complete, and a reader that
falls more than `capacity` rows behind gets only the rows still held.
"""

from __future__ import annotations

import numpy as np

from umm_engine.sim.run import SIGNALS

N_SIGNALS = len(SIGNALS)


class SampleRing:
    """The last `capacity` samples (rows of SIGNALS); `seq` counts every sample ever written."""

    def __init__(self, capacity: int = 1 << 16) -> None:
        self.capacity = capacity
        self.data = np.zeros((capacity, N_SIGNALS))
        self.seq = 0  #: number of samples written; the newest is seq - 1

    def write(self, row: np.ndarray) -> None:
        self.data[self.seq % self.capacity] = row
        self.seq += 1  # published after the row is complete

    def latest(self) -> tuple[int, np.ndarray] | None:
        s = self.seq
        return None if s == 0 else (s - 1, self.data[(s - 1) % self.capacity].copy())

    def since(self, start: int, stop: int | None = None) -> np.ndarray:
        """Rows with sequence numbers in [start, stop) still held (a copy)."""
        stop = self.seq if stop is None else min(stop, self.seq)
        start = max(start, stop - self.capacity + 1)
        if stop <= start:
            return np.zeros((0, N_SIGNALS))
        idx = np.arange(start, stop) % self.capacity
        return self.data[idx].copy()
