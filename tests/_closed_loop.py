"""Independent truth for closed-loop tests: the PFC-alone loop built by python-control."""

from __future__ import annotations

from typing import Any

import control
import numpy as np

import pfcdob

TS = 0.002


def linear_closed_loop(model: pfcdob.FOPDT, true: control.TransferFunction, delay: float,
                       tclrt: float, force: Any, duration: float) -> np.ndarray:
    """PFC alone (no limits) around ``true``, built and simulated by python-control.

    ``force`` is a constant setpoint or its samples. The law
    ``u = k0 (c - y) + vx xm + k0 xm(k-d)``, ``xm = b/(z - a) u``, is the transfer function
    ``U = k0 E / (1 - (vx + k0 z^-d) b/(z - a))``.
    """
    g = pfcdob.PFC(model, TS, tclrt).gains
    dm = pfcdob.discretize(model, TS)
    a, b, d = float(dm.A[0, 0]), float(dm.B[0]), dm.delay
    zd = control.tf([1.0], [1.0] + [0.0] * d, TS)
    xm = control.tf([b], [1.0, -a], TS)
    C = g.k0 * control.feedback(control.tf([1.0], [1.0], TS), (g.vx[0] + g.k0 * zd) * xm,
                                sign=1)
    P = control.c2d(true, TS, "zoh") * control.tf(
        [1.0], [1.0] + [0.0] * int(round(delay / TS)), TS)
    n = int(round(duration / TS))
    t = np.arange(n) * TS
    r = np.broadcast_to(np.asarray(force, dtype=float), (n,))
    return control.forced_response(control.feedback(C * P, 1), t, r).outputs
