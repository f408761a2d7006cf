"""Tests of input linearisation through the static characteristic (pfcdob.InputLinearized).

The independent truth is a Hammerstein plant built from known parts: a static curve
f(u) followed by a unit-gain FOPDT. Behind the exact inverse curve a controller must
see the linear plant alone, so its loop must equal the same controller's loop on the
FOPDT driven directly by the static force.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import pfcdob
from pfcdob.linearization import InputLinearized

TS = 0.002
DYN = pfcdob.FOPDT(1.0, 0.3, 0.04)  # the dynamics, unit static gain


def curve(u):
    """A stiffening static curve, F = 40 u + 150 u^2 (N, u in MPa), increasing for u > -0.13."""
    u = np.asarray(u, dtype=float)
    return 40.0 * u + 150.0 * u * u


class Hammerstein:
    """The static curve, then the dynamics; its ``u`` range is the curve's invertible part."""

    u_min, u_max = -0.1, 0.2

    def __init__(self) -> None:
        self.lin = pfcdob.LTIPlant(DYN, TS)
        self.ts = TS
        self.output = self.lin.output

    def reset(self) -> None:
        self.lin.reset()
        self.output = self.lin.output

    def step(self, u: float) -> float:
        self.output = self.lin.step(float(curve(u)))
        return self.output


def points(n: int = 400):
    u = np.linspace(Hammerstein.u_min, Hammerstein.u_max, n)
    return u, curve(u)


@pytest.mark.parametrize("dob", [False, True])
def test_behind_the_inverse_the_controller_sees_the_linear_plant(dob):
    """The wrapped loop on the Hammerstein plant equals the plain loop on the dynamics."""
    u, f = points()
    kw = dict(cutoff_hz=3.0) if dob else {}
    lin = InputLinearized.design(u, f, DYN, TS, 0.1, u_min=Hammerstein.u_min,
                                 u_max=Hammerstein.u_max, dob=dob, **kw)
    inner = pfcdob.PFCDOB(DYN, TS, 0.1, u_min=float(curve(Hammerstein.u_min)),
                          u_max=float(curve(Hammerstein.u_max)), dob=dob, **kw)
    ref = pfcdob.Sinusoid(3.0, 2.0, 0.5)
    a = pfcdob.simulate(lin, Hammerstein(), ref, 4.0)
    b = pfcdob.simulate(inner, pfcdob.LTIPlant(DYN, TS), ref, 4.0)
    # the linear interpolation of the curve between 400 points: |error| <= 150 du^2 / 8
    du = (Hammerstein.u_max - Hammerstein.u_min) / 399
    assert np.max(np.abs(a.y - b.y)) <= 150.0 * du * du / 8.0 * 5
    np.testing.assert_allclose(curve(a.u), b.u, atol=150.0 * du * du)
    # and it is not the same as a controller designed on one linearisation of the curve
    k = 40.0 + 2 * 150.0 * 0.05
    one = pfcdob.PFCDOB(pfcdob.FOPDT(k, DYN.time_constant, DYN.delay), TS, 0.1,
                        u_min=Hammerstein.u_min, u_max=Hammerstein.u_max, dob=dob, **kw)
    c = pfcdob.simulate(one, Hammerstein(), ref, 4.0)
    assert np.max(np.abs(c.y - b.y)) > 20 * np.max(np.abs(a.y - b.y))


def test_the_curve_and_its_inverse():
    u, f = points(50)
    lin = InputLinearized(pfcdob.PFCDOB(DYN, TS, 0.1), u, f)
    for x in (-0.1, -0.03, 0.0, 0.07, 0.2):
        assert lin.input_for(lin.force_at(x)) == pytest.approx(x, abs=1e-12)
    assert lin.force_at(u[7]) == pytest.approx(f[7], abs=1e-12)
    # beyond the ends: the end segments' slopes
    s = (f[-1] - f[-2]) / (u[-1] - u[-2])
    assert lin.force_at(0.3) == pytest.approx(f[-1] + s * 0.1, rel=1e-12)
    s0 = (f[1] - f[0]) / (u[1] - u[0])
    assert lin.input_for(f[0] - 1.0) == pytest.approx(u[0] - 1.0 / s0, rel=1e-12)
    assert isinstance(lin, pfcdob.Controller)


def test_a_bumpless_start_through_the_curve():
    u, f = points()
    lin = InputLinearized.design(u, f, DYN, TS, 0.1, u_min=-0.1, u_max=0.2, cutoff_hz=3.0)
    lin.reset(u0=0.08, y0=4.3)  # the measurement a little off the curve's 4.16 N
    assert lin.v == pytest.approx(float(curve(0.08)), abs=1e-3)
    assert lin.d_hat == pytest.approx(4.3 - lin.v, abs=1e-9)
    assert lin.step(4.3, 4.3) == pytest.approx(0.08, abs=1e-12)
    lin.reset()
    assert lin.u == 0.0 and lin.d_hat == pytest.approx(-lin.force_at(0.0), abs=1e-12)
    with pytest.raises(ValueError, match="beyond the limits"):
        lin.reset(u0=0.5)


@pytest.mark.parametrize("u, f, message", [
    ([0.0, 0.1, 0.1], [0.0, 1.0, 2.0], "u must increase strictly"),
    ([0.0, 0.1, 0.2], [0.0, 1.0, 1.0], "force must increase strictly"),
    ([0.0, 0.1], [0.0, math.nan], "non-finite"),
    ([0.0], [0.0], "at least 2 points"),
])
def test_a_curve_without_an_inverse_is_refused_in_one_line(u, f, message):
    with pytest.raises(ValueError, match=message):
        InputLinearized(pfcdob.PFCDOB(DYN, TS, 0.1), u, f)


def test_design_refuses_what_it_cannot_honour():
    u, f = points(20)
    with pytest.raises(ValueError, match="rate_limit is not available"):
        InputLinearized.design(u, f, DYN, TS, 0.1, u_min=-0.1, u_max=0.2, rate_limit=1.0)
    with pytest.raises(TypeError, match="FOPDT"):
        InputLinearized.design(u, f, "model", TS, 0.1, u_min=-0.1, u_max=0.2)
    with pytest.raises(ValueError, match="u_min"):
        InputLinearized(pfcdob.PFCDOB(DYN, TS, 0.1), u, f, u_min=0.3, u_max=0.2)


def test_the_ramps_characteristic_is_the_mean_of_its_branches():
    from pfcdob.staircase import StaticMap

    sm = StaticMap(np.array([0.01, 0.02, 0.03, 0.04]), np.array([1.0, math.nan, 3.0, math.nan]),
                   np.array([1.2, 2.2, 3.4, math.nan]), 0.0)
    u, f = sm.characteristic()
    np.testing.assert_array_equal(u, [0.01, 0.02, 0.03])
    np.testing.assert_allclose(f, [1.1, 2.2, 3.2])


def _docs_table() -> dict[tuple[str, str, str], dict[str, list[float]]]:
    """The measured table of docs/identification.md (tools/docs_figures.py writes it, and
    tests/test_docs_figures.py holds it fresh)."""
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "docs" / "identification.md").read_text()
    block = text.split("<!-- figures:input_linearization -->")[1].split("<!-- /figures")[0]
    rows = {}
    for line in [ln for ln in block.strip().splitlines() if ln.startswith("|")][2:]:
        cells = [c.strip() for c in line.strip("|").split("|")]
        nums = [[float(v) for v in c.rstrip(" s%N").split(" / ")] for c in cells[3:]]
        rows[tuple(cells[:3])] = {"settle": nums[0], "over": nums[1], "sin": nums[2]}
    return rows


def test_what_the_docs_say_of_the_measured_table():
    """The prose beside the table (docs/identification.md) is what the table shows."""
    rows = _docs_table()
    hammer = next(k[0] for k in rows if k[0].startswith("finger without creep"))
    for c in ("PFC", "PFC+DOB"):
        one, inv = rows[("experiment plant", c, "one FOPDT")], rows[("experiment plant", c,
                                                                      "inverse curve")]
        for i in (1, 2):  # the 2 and 3 N steps: settling more than halved, overshoot cut
            assert inv["settle"][i] < 0.5 * one["settle"][i]
            assert inv["over"][i] < 0.5 * one["over"][i]
        one, inv = rows[("nominal finger", c, "one FOPDT")], rows[("nominal finger", c,
                                                                  "inverse curve")]
        assert inv["settle"][1] > one["settle"][1] and inv["settle"][2] > one["settle"][2]
        one, inv = rows[(hammer, c, "one FOPDT")], rows[(hammer, c, "inverse curve")]
        assert max(inv["settle"]) <= 0.4
        assert all(a <= b for a, b in zip(inv["over"], one["over"], strict=True))
        assert max(inv["over"]) < max(one["over"])


def test_reset_is_the_rest_at_zero_even_off_the_origin():
    """A curve that does not pass through (0, 0): after reset(), step(0, 0) returns 0."""
    u = np.array([-0.1, 0.0, 0.1, 0.2])
    f = np.array([-3.0, 0.4, 4.0, 6.0])
    lin = InputLinearized.design(u, f, DYN, TS, 0.1, u_min=-0.1, u_max=0.2, cutoff_hz=3.0)
    lin.reset()
    assert lin.u == 0.0 and lin.v == pytest.approx(0.4)
    assert lin.step(0.0, 0.0) == pytest.approx(0.0, abs=1e-12)
