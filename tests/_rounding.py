"""Rounding bounds for comparing two floating-point implementations of one controller.

Two implementations of the same recursion (the exported C and :class:`pfcdob.PFCDOB`,
a compiled kernel and the general path, a scheduled table and the plain design) compute
the same real numbers in another order, so their results differ by rounding. How much
follows from the computation, not from the machine that ran it first:

1. **Local error.** Per sample each state and the output are a dot product of at most
   ``n`` terms (a row of ``[A B]`` or ``[C D]`` of the controller's linear realization,
   :meth:`pfcdob.PFCDOB.to_lti`). A dot product of ``n`` terms computed in any order
   (with or without fused multiply-adds) is within ``gamma_n = n eps / (1 - n eps)``
   times the sum of the absolute terms (Higham, *Accuracy and Stability of Numerical
   Algorithms*, 2nd ed., eq. 3.5). Both implementations are that close to the exact
   recursion, so the local difference is at most ``2 gamma_n |row| . |state, input|``.
   Rounding the design's constants themselves (the same numbers in both: C prints
   them with 17 digits, which read back exactly) adds nothing.
2. **Propagation.** A local difference at sample ``j`` reaches the output at sample
   ``k`` through the recursion's impulse response ``C A^(k-j)``. So

       |u_1(k) - u_2(k)| <= sum_{j<=k} ||C A^(k-j)||_1 * l(j) + l_out(k)

   The PFC's parallel model gives the controller a pole at z = 1 (its integral
   action): ``||C A^i||_1`` does not decay, and the bound grows with the number of
   samples, as a rounding error kept by an integrator does.
3. **Limits.** Clipping is 1-Lipschitz and breaks the loop through the model, so a
   saturated sample propagates no more than the linear recursion does; the bound
   is taken on the linear realization driven by the recorded inputs. Past the limits
   that realization winds up (its u reached 8 MPa on the finger run where the clipped
   controller stayed within 0.43 MPa), so its states, and the bound, are larger than
   the clipped controller's: an assumption measured on these runs, not a theorem.

A scheduled controller is linear at each frozen design (``ctl.at(force)``); the bound
is the largest over the designs of its table.
"""

from __future__ import annotations

import numpy as np
from scipy import sparse

EPS64 = float(np.finfo(np.float64).eps)


def _gamma(n: int, eps: float) -> float:
    return n * eps / (1.0 - n * eps)


def linear_bound(systems, inputs: np.ndarray, eps: float = EPS64) -> np.ndarray:
    """Per-sample bound on the difference of two evaluations of a recursion (see module).

    Parameters
    ----------
    systems : sequence of control.StateSpace
        Discrete linear realizations of one shape (one output); the bound is the
        largest over them (the designs of a scheduled table).
    inputs : ndarray, shape (N, m)
        The recorded inputs (non-finite samples, which both implementations hold,
        are taken as 0).
    eps : float
        Machine epsilon of the arithmetic.

    Returns
    -------
    ndarray, shape (N,)
    """
    mats = [[np.atleast_2d(np.asarray(m, dtype=float)) for m in (s.A, s.B, s.C, s.D)]
            for s in systems]
    A, B, C, D = (np.stack([m[i] for m in mats]) for i in range(4))  # (S, n, n) ...
    v = np.where(np.isfinite(inputs), inputs, 0.0)
    n_state = int(np.count_nonzero(np.concatenate([A, B], axis=2), axis=2).max(initial=1))
    n_out = int(np.count_nonzero(np.concatenate([C, D], axis=2), axis=2).max(initial=1))
    g_state, g_out = 2 * _gamma(n_state, eps), 2 * _gamma(n_out, eps)
    N, S, n = len(v), A.shape[0], A.shape[1]
    # all designs as one block-diagonal system: the realizations are sparse (a delay line
    # per setpoint and input), so a sparse product per sample is cheap where a dense one
    # costs (S n)^2
    A_all = sparse.block_diag([sparse.csr_matrix(a) for a in A], format="csr")  # (S n, S n)
    absA_all = abs(A_all)
    B_all = B.reshape(S * n, -1)  # every design sees the same inputs
    # ||C A^i||_1 for every design: the propagation of a unit local difference
    l1 = np.empty((N, S))
    row = C[:, 0, :].reshape(S * n)
    AT = A_all.T.tocsr()
    for i in range(N):
        l1[i] = np.abs(row).reshape(S, n).sum(axis=1)
        row = AT @ row
    # the states of every design driven by the recorded inputs, and each sample's local
    # differences (per sample: the arrays of all samples at once would be N S n large)
    absB_all = np.abs(B_all)
    av = np.abs(v)
    absC = np.abs(C[:, 0, :])
    absD_av = av @ np.abs(D[:, 0, :]).T  # (N, S)
    local = np.empty((N, S))
    out = np.empty((N, S))
    x = np.zeros(S * n)
    for k in range(N):
        ax = np.abs(x)
        local[k] = (absA_all @ ax + absB_all @ av[k]).reshape(S, n).max(axis=1, initial=0.0)
        out[k] = (absC * ax.reshape(S, n)).sum(axis=1)
        x = A_all @ x + B_all @ v[k]
    local *= g_state
    out = g_out * (out + absD_av)
    # bound(k) = sum_{j<k} l1[k-1-j] local[j] + out[k]: a causal convolution per design
    prop = _through(l1, local)
    bound = np.vstack([np.zeros((1, S)), prop[:-1]]) + out
    return bound.max(axis=1)


def _impulse_l1(systems, n: int) -> np.ndarray:
    """``|h(i)|``, the largest over ``systems`` (one input, one output), i = 0..n-1."""
    mats = [[np.atleast_2d(np.asarray(m, dtype=float)) for m in (s.A, s.B, s.C, s.D)]
            for s in systems]
    A, B, C, D = (np.stack([m[i] for m in mats]) for i in range(4))
    S, m = A.shape[:2]
    A_all = sparse.block_diag([sparse.csr_matrix(a) for a in A], format="csr")
    c = C[:, 0, :]
    h = np.empty((n, S))
    h[0] = np.abs(D[:, 0, 0])
    x = B[:, :, 0].reshape(S * m)
    for i in range(1, n):
        h[i] = np.abs((c * x.reshape(S, m)).sum(axis=1))
        x = A_all @ x
    return h.max(axis=1)


def _through(h: np.ndarray, bound: np.ndarray) -> np.ndarray:
    """``sum_j h(k-j) bound(j)``: a difference bounded by ``bound`` (columns: designs)
    passed through a system with impulse magnitudes ``h`` (FFT convolution; its own
    rounding, 1e-16 of the largest value, is far below the bound's margin)."""
    from scipy.signal import fftconvolve

    h2 = h if h.ndim == 2 else h[:, None]
    b2 = bound if bound.ndim == 2 else bound[:, None]
    h2, b2 = np.broadcast_arrays(h2, b2)  # one length; one column or one per design
    out = np.clip(fftconvolve(b2, h2, axes=0)[: len(b2)], 0.0, None)
    return out if bound.ndim == 2 or h.ndim == 2 else out[:, 0]


def controller_bounds(ctl, r: np.ndarray, y: np.ndarray, u: np.ndarray, d_hat: np.ndarray,
                      eps: float = EPS64, preview: bool = False) -> dict[str, np.ndarray]:
    """Bounds on two implementations' ``u``, ``d_hat`` and ``prediction`` (see module).

    ``u``: :func:`linear_bound` of the whole controller on ``(r, y)``. ``d_hat``: the
    observer's own rounding on ``(u(k-1), y)`` plus the difference of ``u(k-1)``
    passed through its u-path ``F_u``. ``prediction`` ``y + yM(k) - yM(k-d)``
    (plus the error-polynomial terms, bounded with them): the model's own rounding
    on its input ``u + d_hat`` plus those inputs' differences through the model, twice
    (``yM(k)`` and ``yM(k-d)``), and the sum's three roundings.
    A scheduled controller: the largest over the designs of its table. With
    ``preview``, ``r`` is the furthest previewed setpoint ``r(k + H - 1)``
    (:meth:`pfcdob.PFCDOB.to_lti` with ``preview=True``).
    """
    designs = ([ctl.at(float(f)) for f in ctl.schedule_forces]
               if getattr(ctl, "model_map", None) is not None else [ctl])
    n = len(r)
    fin = np.isfinite(u)
    u = np.where(fin, u, 0.0)
    yv = np.where(np.isfinite(y), y, 0.0)
    b_u = linear_bound([d.to_lti(preview) for d in designs], np.column_stack([r, y]), eps)
    out = {"u": b_u}
    u_prev = np.concatenate([[0.0], u[:-1]])
    b_prev = np.concatenate([[0.0], b_u[:-1]])
    if designs[0].dob is not None:
        dobs = [d.dob.to_lti() for d in designs]
        own = linear_bound(dobs, np.column_stack([u_prev, yv]), eps)
        b_d = own + _through(_impulse_l1([s[0, 0] for s in dobs], n), b_prev)
    else:
        b_d = np.zeros(n)
    out["d_hat"] = b_d
    # the model's input is u_pfc = u + d_hat (the nominalised input)
    models = [d.pfc.model.to_ss() for d in designs]
    u_m = np.abs(u) + np.abs(np.where(np.isfinite(d_hat), d_hat, 0.0))
    b_ym = (linear_bound(models, u_m.reshape(-1, 1), eps)
            + _through(_impulse_l1(models, n), b_u + b_d))
    b_ym = np.maximum.accumulate(b_ym)  # yM(k - d - w) is bounded by the largest so far
    pe = max(float(np.sum(np.abs(d.pfc.gains.prediction_error_gains))) for d in designs)
    terms = np.max(np.abs(yv)) * (1.0 + 2.0 * pe) + np.abs(yv)  # |C x| + sum |pe| |e|
    n_terms = 2 + 2 * max(len(d.pfc.gains.prediction_error_gains) for d in designs)
    out["prediction"] = (1.0 + pe) * b_ym + 2 * _gamma(n_terms, eps) * terms
    return out


def integrator_bound(ctl, signal: float, n: int, eps: float = EPS64) -> np.ndarray:
    """A simpler bound where the realization of :meth:`to_lti` is not a faithful error model.

    A model with an error polynomial (``error_degree >= 1``) or of higher order gives a
    realization whose hidden modes (a Jordan block at z = 1) make :func:`linear_bound`
    vacuous. The controller itself keeps rounding in one integrating mode (the parallel
    model's) whose per-sample gain on the command is 1 at low frequency: each sample adds
    at most one local difference of ``2 gamma_n M`` (``n`` the terms of a row of the
    realization, M the largest term: its largest coefficient times ``signal``, the
    largest setpoint or measurement), so after k samples
    ``|delta u| <= 2 gamma_n M (k + 1)``.
    """
    s = ctl.to_lti()
    AB = np.abs(np.hstack([np.atleast_2d(s.A), np.atleast_2d(s.B)]))
    terms = int(np.count_nonzero(AB, axis=1).max(initial=1))
    return 2 * _gamma(terms, eps) * float(AB.max()) * signal * (np.arange(n) + 1.0)
