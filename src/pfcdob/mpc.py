"""A linear MPC baseline solved by OSQP every sample, for comparison with PFC.

The model is the FOPDT's ZOH discretisation with the dead time handled by
state augmentation (the last d inputs are states). Like PFC it runs an
independent model fed the applied input and corrects the predictions by the
current model error ``e(k) = y(k) - yM(k)`` (offset-free for constant
disturbances). Cost over the horizon N:

    sum_{i=1}^{N} (yM(k+i) + e(k) - r)^2 + lam sum_{i=0}^{N-1} (u(k+i) - u(k+i-1))^2

subject to the model and ``u_min <= u <= u_max``; a sparse QP set up once,
updated and warm-started each sample.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import osqp
from scipy import sparse

from pfcdob import _validate
from pfcdob.models import check_positive, discretize

__all__ = ["MPCController"]


class MPCController:
    """Linear MPC with input limits, solved by OSQP (warm start) at every sample.

    Parameters
    ----------
    model : FOPDT, control.TransferFunction or control.StateSpace
        Prediction model (ZOH at ``ts``; dead time augmented as states).
    ts : float
        Sample time in s.
    horizon : int
        Prediction horizon N in samples (default 50).
    move_weight : float
        Weight ``lam`` on input moves relative to the output error (default
        chosen so that the move weight is ``1e-2 / K^2`` of the output weight
        for a model of DC gain K).
    u_min, u_max : float, optional
        Input limits.
    delay : float, optional
        Dead time in s (default: the FOPDT's).
    eps : float
        OSQP's absolute and relative convergence tolerance (``eps_abs`` and
        ``eps_rel``, default 1e-6; solution polishing is off). Larger is faster
        per sample and less exact.

    Raises
    ------
    ValueError
        For ``ts <= 0``, ``horizon`` not an integer >= 1 or not longer than the
        model's dead time in samples, ``move_weight <= 0``,
        ``u_min > u_max`` or a model :func:`~pfcdob.models.discretize` rejects.
    """

    def __init__(
        self,
        model: Any,
        ts: float = 0.002,
        *,
        horizon: int = 50,
        move_weight: float | None = None,
        u_min: float | None = None,
        u_max: float | None = None,
        delay: float | None = None,
        eps: float = 1e-6,
    ) -> None:
        ts = check_positive("ts", ts)
        if int(horizon) != horizon or horizon < 1:
            raise ValueError(f"horizon must be an integer >= 1, got {horizon!r}")
        self.u_min, self.u_max = _validate.limits(u_min, u_max)
        dm = discretize(model, ts, delay)
        if int(horizon) <= dm.delay:
            raise ValueError(f"horizon ({int(horizon)} samples) must be longer than the "
                             f"model's dead time ({dm.delay} samples, {dm.delay * ts:g} s): "
                             "within it no input reaches the output, and the MPC would "
                             "command nothing")
        self.ts, self.horizon, self.delay_samples = ts, int(horizon), dm.delay
        self.preview_horizon = 1
        n, d, N = dm.order, dm.delay, int(horizon)
        na = n + d
        A = np.zeros((na, na))
        B = np.zeros(na)
        A[:n, :n] = dm.A
        if d == 0:
            B[:n] = dm.B
        else:
            A[:n, n + d - 1] = dm.B  # x+ = A x + B u(k-d); u(k-d) is the last chain state
            B[n] = 1.0  # chain: s0+ = u(k), s_j+ = s_{j-1}
            for j in range(1, d):
                A[n + j, n + j - 1] = 1.0
        C = np.zeros(na)
        C[:n] = dm.C
        self._A, self._B, self._C = A, B, C
        self._n, self._na = n, na
        gain = abs(dm.dc_gain) or 1.0
        lam = (1e-2 / gain**2) if move_weight is None else check_positive("move_weight",
                                                                         move_weight)
        self.move_weight = lam
        # variables z = [x_1..x_N (na each), u_0..u_{N-1}]
        nx = N * na
        Px = sparse.kron(sparse.eye(N), sparse.csc_matrix(2.0 * np.outer(C, C)))
        Dm = sparse.eye(N) - sparse.eye(N, k=-1)
        Pu = 2.0 * lam * (Dm.T @ Dm)
        self._P = sparse.block_diag([Px, Pu], format="csc")
        # dynamics: x_{i+1} - A x_i - B u_i = 0 (x_0 known: rhs A x_0)
        Ax = sparse.eye(nx) - sparse.kron(sparse.eye(N, k=-1), sparse.csc_matrix(A))
        Bu = -sparse.kron(sparse.eye(N), sparse.csc_matrix(B.reshape(-1, 1)))
        Aeq = sparse.hstack([Ax, Bu])
        Ain = sparse.hstack([sparse.csc_matrix((N, nx)), sparse.eye(N)])
        self._Acon = sparse.vstack([Aeq, Ain], format="csc")
        lo = -1e30 if math.isinf(self.u_min) else self.u_min
        hi = 1e30 if math.isinf(self.u_max) else self.u_max
        self._l = np.concatenate([np.zeros(nx), np.full(N, lo)])
        self._u = np.concatenate([np.zeros(nx), np.full(N, hi)])
        self._q = np.zeros(nx + N)
        self._nx = nx
        self._Crep = np.tile(C, N)
        self._solver = osqp.OSQP()
        self._solver.setup(self._P, self._q, self._Acon, self._l, self._u, warm_starting=True,
                           verbose=False, eps_abs=eps, eps_rel=eps, polishing=False)
        self.reset()

    def reset(self) -> None:
        """Zero the model state and the last input (the OSQP warm start is kept)."""
        self._x = np.zeros(self._na)
        self._u_last = 0.0
        self.d_hat = 0.0
        self.prediction = 0.0
        self.model_output = math.nan  # not tracked for the MPC baseline
        self.u = 0.0
        self.last_status = ""

    def step(self, setpoint: float, y: float, preview: Sequence[float] | None = None) -> float:
        """Measurement y(k) in, input u(k) out (one OSQP solve).

        Parameters
        ----------
        setpoint : float
            Reference in output units (N), held constant over the horizon.
        y : float
            Measurement ``y(k)`` in output units (N).
        preview : sequence of float, optional
            Future references; ignored (``preview_horizon`` is 1), accepted for
            the controller protocol.

        Returns
        -------
        float
            ``u(k)`` in input units (MPa), the first move of the QP's solution,
            clipped to ``[u_min, u_max]``; if OSQP returns no finite solution the
            previous input is held (the status is in ``last_status``).

        Raises
        ------
        TypeError, ValueError
            If ``setpoint`` or ``y`` is not a finite number.
        """
        setpoint, y = _validate.check_sample(setpoint, y)
        x0 = self._x
        e = y - float(self._C @ x0)  # the model's x includes the delay chain
        # prediction of the plant output d samples ahead: model output after d steps of
        # the inputs already applied, plus the current error
        self.prediction = float(self._C @ self._advance(x0, self.delay_samples)) + e
        nx = self._nx
        self._q[:nx] = 2.0 * (e - setpoint) * self._Crep
        self._q[nx] = -2.0 * self.move_weight * self._u_last
        ax0 = self._A @ x0
        self._l[: self._na] = ax0
        self._u[: self._na] = ax0
        s = self._solver
        s.update(q=self._q, l=self._l, u=self._u)
        res = s.solve(raise_error=False)
        self.last_status = str(res.info.status)
        u = float(res.x[nx]) if res.x is not None and np.all(np.isfinite(res.x[nx:nx + 1])) \
            else self._u_last
        u = min(max(u, self.u_min), self.u_max)
        self._x = ax0 + self._B * u
        self._u_last = u
        self.u = u
        return u

    def _advance(self, x: np.ndarray, steps: int) -> np.ndarray:
        """Free response of the augmented model (the chain holds the applied inputs)."""
        for _ in range(steps):
            x = self._A @ x
        return x

    def __repr__(self) -> str:
        return (f"MPCController(ts={self.ts!r}, horizon={self.horizon}, "
                f"delay={self.delay_samples} samples, u_min={self.u_min!r}, u_max={self.u_max!r})")
