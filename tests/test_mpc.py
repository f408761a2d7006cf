"""The OSQP MPC baseline against an explicit least-squares solution."""

import math

import numpy as np
import pytest

import pfcdob
from pfcdob.mpc import MPCController

TS = 0.002
M = pfcdob.FOPDT(30.0, 0.15, 0.01)


def _explicit_u0(mpc, x0, e, r, u_last):
    """Unconstrained optimum by stacking the predictions and solving with lstsq."""
    A, B, C, N, lam = mpc._A, mpc._B, mpc._C, mpc.horizon, mpc.move_weight
    # y_i = C A^i x0 + sum_{j<i} C A^{i-1-j} B u_j, i = 1..N
    G = np.zeros((N, N))
    f = np.zeros(N)
    Ai = np.eye(len(x0))
    for i in range(1, N + 1):
        Ai = A @ Ai
        f[i - 1] = C @ Ai @ x0
        for j in range(i):
            G[i - 1, j] = C @ np.linalg.matrix_power(A, i - 1 - j) @ B
    D = np.eye(N) - np.eye(N, k=-1)
    d0 = np.zeros(N)
    d0[0] = u_last
    lhs = np.vstack([G, math.sqrt(lam) * D])
    rhs = np.concatenate([r - e - f, math.sqrt(lam) * d0])
    return np.linalg.lstsq(lhs, rhs, rcond=None)[0][0]


def test_unconstrained_step_matches_least_squares():
    mpc = MPCController(M, TS, horizon=20, eps=1e-9)
    plant = pfcdob.LTIPlant(pfcdob.FOPDT(36.0, 0.2, 0.01), TS, noise_std=0.01, seed=1)
    y = plant.output
    for _ in range(40):
        x0, ul = mpc._x.copy(), mpc._u_last
        e = y - mpc._C @ x0
        expected = _explicit_u0(mpc, x0, e, 1.0, ul)
        u = mpc.step(1.0, y)
        assert u == pytest.approx(expected, rel=1e-4, abs=1e-7)
        y = plant.step(u)


def test_limits_and_offset_free_tracking():
    mpc = MPCController(M, TS, horizon=50, u_min=0.0, u_max=0.06)
    plant = pfcdob.LTIPlant(pfcdob.FOPDT(40.0, 0.2, 0.01), TS, disturbance=-0.005)
    res = pfcdob.simulate(mpc, plant, 1.5, 2.0)
    assert res.u.min() >= 0.0 and res.u.max() <= 0.06
    assert abs(res.y[-1] - 1.5) < 5e-3


def test_mpc_bad_arguments():
    with pytest.raises(ValueError, match="horizon"):
        MPCController(M, TS, horizon=0)
    with pytest.raises(ValueError, match="u_min"):
        MPCController(M, TS, u_min=1.0, u_max=0.0)
    with pytest.raises(ValueError, match="non-finite"):
        MPCController(M, TS).step(1.0, math.nan)


def test_a_horizon_within_the_dead_time_is_refused_in_one_line():
    import pfcdob
    from pfcdob.mpc import MPCController

    model = pfcdob.FOPDT(52.8, 0.385, 0.142)  # 71 samples of dead time
    for n in (1, 50, 71):
        with pytest.raises(ValueError, match=r"must be longer than the model's dead time \(71"):
            MPCController(model, 0.002, horizon=n)
    ctl = MPCController(model, 0.002, horizon=72, u_min=-0.4, u_max=0.2)
    assert ctl.step(2.0, 0.0) != 0.0  # just past the dead time, the input reaches y
