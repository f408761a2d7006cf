"""The closed loop of the compiled PFC (+DOB) and the virtual finger, in one compiled loop.

:func:`pfcdob.simulate` steps a controller and a plant through their Python methods,
about 8 us a sample. When the controller is a plain :class:`pfcdob.PFCDOB` (compiled,
unscheduled) and the plant a :class:`pfcdob.BalloonFinger` (or a plant that hands over
one, with its input limits: the tuner's safe plant), :func:`run` runs the same kernels
(:func:`pfcdob._kernels.pfcdob1_step`, :func:`pfcdob._finger_kernel.finger_step`) from one
compiled loop instead, the same operations in the same order on the same vectors, so
that every recorded sample and the state left behind are bit for bit those of the
Python loop (tests/test_fused.py compares them).

The loop leaves whenever the Python loop would do something it does not: at the end of
the finger's block of noise samples (Python draws the next block, and the loop goes on),
before a non-finite measurement (the Python loop raises for it there), or after a
non-finite input (the plant's ``step`` raises for it). :func:`run` returns the sample it
stopped at; the caller runs the rest through the Python loop.
"""

from __future__ import annotations

import math
from typing import Any

import numba
import numpy as np

from pfcdob import _finger_kernel as fk
from pfcdob import _kernels as kernels

#: why :func:`finger_loop` returned
DONE, NOISE, BAD_Y, BAD_U = range(4)


@numba.njit(cache=True, inline="always")
def _plant_step(fs, fp, u, z, lo, hi, hold, y):
    """One sample of the plant: ``u`` clipped to ``[lo, hi]``, the finger stepped with the
    noise sample ``z``; ``(y, y_plant, held)``: the measurement the loop goes on with
    (with ``hold``, the last finite ``y`` in place of a non-finite one, ``held`` 1)."""
    v = u
    if v < lo:
        v = lo
    if v > hi:
        v = hi
    y_plant = fk.finger_step(fs, fp, v, z)
    if np.isfinite(y_plant) or not hold:
        return y_plant, y_plant, 0
    return y, y_plant, 1


@numba.njit(cache=True)
def finger_loop(k, n, cs, cp, fs, fp, z, zi, r, h, y, lo, hi, hold, Y, U, DH, PRED, MO, d):
    """Samples ``k`` .. ``n - 1`` of the loop; ``(status, k, zi, y, y_plant, missing, pred)``.

    ``cs``, ``cp``: the controller's state and parameters; ``fs``, ``fp``: the finger's;
    ``z[zi:]`` the noise samples left of its block; ``r`` the setpoints (``h`` > 0: the
    controller previews ``r[k:k + h]``); ``y`` the measurement y(k); each input is
    clipped to ``[lo, hi]`` before the finger; ``hold``: a non-finite measurement is
    replaced by the last finite one (counted in ``missing``) instead of ending the loop.
    Records y, u, d^, the prediction of y(k + d) and the model output as
    :class:`pfcdob.loop.LoopRecorder` does; ``pred`` is the last sample's prediction.
    """
    missing = 0
    y_plant = y
    pred = np.nan
    while k < n:
        if not (np.isfinite(y) and np.isfinite(r[k])):
            return BAD_Y, k, zi, y, y_plant, missing, pred
        if zi == z.shape[0]:
            return NOISE, k, zi, y, y_plant, missing, pred
        if h > 0:
            u, dh, pred = kernels.pfcdob1_step_preview(cs, cp, r[k], y, r[k:k + h])
        else:
            u, dh, pred = kernels.pfcdob1_step(cs, cp, r[k], y)
        Y[k] = y
        U[k] = u
        DH[k] = dh
        MO[k] = y - cs[kernels.S_E]
        if k + d < n:
            PRED[k + d] = pred
        if not np.isfinite(u):
            return BAD_U, k, zi, y, y_plant, missing, pred
        y, y_plant, held = _plant_step(fs, fp, u, z[zi], lo, hi, hold, y)
        zi += 1
        missing += held
        k += 1
    return DONE, k, zi, y, y_plant, missing, pred


def _account(finger: Any, done: Any, zi: int, y_plant: float, missing: int, y: float
             ) -> None:
    """What the compiled samples did, given back to the finger (its noise index, its last
    measurement) and to the plant around it (``done``: samples, held ones, output)."""
    stepped = zi - finger._zi
    finger._zi = zi
    if stepped:
        finger._y = float(y_plant)
    if done is not None:
        done(stepped, missing, y)


def run(controller: Any, plant: Any, rec: Any, r_ext: np.ndarray, n: int, horizon: int,
        y: float) -> tuple[int, float]:
    """Run samples 0 .. n - 1 compiled when the pair allows it; ``(k, y)`` where it stopped.

    ``k`` is 0 when it does not apply (another controller or plant); the Python loop
    takes over from ``k`` with the measurement ``y``. ``horizon`` is the preview's
    length (0: none). The controller and the plant are left as their own ``step``
    would leave them after ``k`` samples.
    """
    vec = controller._fused_vectors() if hasattr(controller, "_fused_vectors") else None
    hand = plant._fused_finger() if hasattr(plant, "_fused_finger") else None
    if vec is None or hand is None or rec.u_min != -math.inf or rec.u_max != math.inf:
        return 0, y
    cs, cp = vec
    finger, lo, hi, hold, done = hand
    r = np.ascontiguousarray(r_ext, dtype=float)
    k = 0
    y_plant = math.nan
    last_pred = math.nan
    while True:
        status, k, zi, y, y_plant, missing, pred = finger_loop(
            k, n, cs, cp, finger._s, finger._kp, finger._z, finger._zi, r, int(horizon),
            float(y), float(lo), float(hi), bool(hold), rec.y, rec.u, rec.d_hat,
            rec.prediction, rec.model_output, int(rec.d))
        if zi > finger._zi or status == BAD_U:  # the controller stepped in this call
            last_pred = float(pred)
        _account(finger, done, zi, y_plant, missing, y)
        if status == NOISE:
            finger._refill_noise()
            continue
        break
    if k > 0 or status == BAD_U:
        last = k if status == BAD_U else k - 1
        controller._fused_done(float(rec.y[last]), float(rec.u[last]),
                               float(rec.d_hat[last]), last_pred)
    if status == BAD_U:
        plant.step(float(rec.u[k]))  # raises, as the Python loop's step would
        raise AssertionError("unreachable: the plant took a non-finite input")  # pragma: no cover
    return k, float(y)


@numba.njit(cache=True)
def finger_drive(k, fs, fp, z, zi, u, lo, hi, hold, y, Y, T):
    """The finger driven open loop by ``u[k:]``; ``(k, zi, y, y_plant, missing)``.

    ``Y[k]`` the measurement after ``u[k]`` (the last finite one with ``hold``), ``T[k]``
    the noise-free force then; stops at the end of the noise block and before a
    non-finite input, as :func:`finger_loop`.
    """
    missing = 0
    y_plant = y
    while k < u.shape[0]:
        if zi == z.shape[0] or not np.isfinite(u[k]):
            return k, zi, y, y_plant, missing
        y, y_plant, held = _plant_step(fs, fp, u[k], z[zi], lo, hi, hold, y)
        zi += 1
        missing += held
        Y[k] = y
        T[k] = fs[fk.X_FORCE]
        k += 1
    return k, zi, y, y_plant, missing


def drive(plant: Any, u: np.ndarray, true_force: bool = False
          ) -> tuple[np.ndarray, np.ndarray | None]:
    """``plant.step(u[k])`` for each k: the measurements, and the noise-free forces.

    Compiled when the plant hands over a virtual finger (:func:`run`'s condition), bit
    for bit the Python loop's; otherwise that loop. ``true_force``: also the plant's
    ``true_force`` after each step (None when it has none).
    """
    u = np.ascontiguousarray(u, dtype=float)
    n = u.shape[0]
    Y = np.empty(n)
    has_true = true_force and hasattr(plant, "true_force")
    T = np.empty(n) if has_true else None
    hand = plant._fused_finger() if hasattr(plant, "_fused_finger") else None
    k = 0
    if hand is not None:
        finger, lo, hi, hold, done = hand
        y = float(plant.output)
        scratch = T if T is not None else np.empty(n)
        while k < n:
            k, zi, y, y_plant, missing = finger_drive(
                k, finger._s, finger._kp, finger._z, finger._zi, u, float(lo), float(hi),
                bool(hold), float(y), Y, scratch)
            _account(finger, done, zi, y_plant, missing, y)
            if k < n and zi == finger._z.shape[0]:
                finger._refill_noise()
            elif k < n:
                break  # a non-finite input: the Python loop's step raises for it
    step = plant.step
    for j in range(k, n):
        Y[j] = step(float(u[j]))
        if T is not None:
            T[j] = float(plant.true_force)
    return Y, T
