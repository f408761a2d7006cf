"""A multi-channel backend with a fault on one channel, or on every one, for a while."""

from __future__ import annotations

import numpy as np

from pfcdob.hw.backends import ReadTimeout


class Flaky:
    """A hand backend whose channel ``ch`` reads NaN for reads [k0, k0 + n) (counted
    from 0), or whose whole read times out there (``ch=None``)."""

    def __init__(self, inner, ch, k0, n=10**9):
        self.inner, self.ch, self.k0, self.n, self.k = inner, ch, k0, n, -1
        self.channels = inner.channels

    def read(self, timeout=0.0):
        self.k += 1
        y = self.inner.read(timeout)
        if self.k0 <= self.k < self.k0 + self.n:
            if self.ch is None:
                raise ReadTimeout("no sample")
            y = y.copy()
            y[self.ch] = np.nan
        return y

    def write(self, u, safe=False):
        self.inner.write(u, safe)

    def confirm_safe(self, timeout):
        return self.inner.confirm_safe(timeout)

    def close(self):
        self.inner.close()
