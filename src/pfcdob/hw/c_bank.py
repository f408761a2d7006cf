"""C for a bank of controllers: N channels' exports and one ``pfcdob_bank_step`` over them.

Each channel ``k`` is the one-controller export of its design
(:func:`pfcdob.hw.c_export.render_c`) with every ``pfcdob_``/``PFCDOB_`` name
prefixed ``pfcdob_c<k>_``/``PFCDOB_C<k>_`` (files ``pfcdob_c<k>_ctl.h and pfcdob_c<k>_ctl.c``): the
same statements, so channel ``k`` of the bank computes what the single export of
its design computes, bit for bit (tests/test_c_bank.py), and the single export is
checked against :meth:`pfcdob.PFCDOB.step` by tests/test_c_export.py.
``pfcdob_bank.h and pfcdob_bank.c`` hold ``struct pfcdob_bank`` (one state per channel) and::

    void pfcdob_bank_init(struct pfcdob_bank *b);
    void pfcdob_bank_step(struct pfcdob_bank *b, const pfcdob_bank_real r[],
                          const pfcdob_bank_real y[], pfcdob_bank_real u[]);
    void pfcdob_bank_reset_at(struct pfcdob_bank *b, const pfcdob_bank_real u0[],
                              const pfcdob_bank_real y0[]);

No heap, no libm, as one channel's export (docs/embedded.md, docs/hand.md).
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from pfcdob.hw.c_export import render_c

__all__ = ["MAX_BANK", "BankExport", "render_bank_c"]

#: the most channels a bank export takes
MAX_BANK = 64

_LOWER = re.compile(r"\bpfcdob_")
_UPPER = re.compile(r"\bPFCDOB_")


@dataclass(frozen=True)
class BankExport:
    """The generated sources of a bank: ``files()`` maps each file name to its text.

    Attributes
    ----------
    channels : int
    single_precision : bool
    texts : tuple of (str, str)
        ``(file name, text)`` pairs, the channels' first, then the bank's.
    """

    channels: int
    single_precision: bool
    texts: tuple[tuple[str, str], ...]

    def files(self) -> dict[str, str]:
        """``{file name: text}``."""
        return dict(self.texts)


def _prefixed(text: str, k: int) -> str:
    """One channel's export with its names prefixed (``pfcdob_ctl.h`` included as its own)."""
    text = _LOWER.sub(f"pfcdob_c{k}_", text)
    return _UPPER.sub(f"PFCDOB_C{k}_", text)


def render_bank_c(controllers: Sequence[Any], *, single_precision: bool = False,
                  provenance: Mapping[str, str] | None = None,
                  date: str | None = None) -> BankExport:
    """Generate the C sources of a bank of controllers (nothing is written).

    Parameters
    ----------
    controllers : sequence of PFCDOB, PFC or pfcdob.modelio.Design
        One designed controller per channel (any that :func:`render_c` takes), all at
        one sample time.
    single_precision : bool
        ``float`` code (default ``double``), for every channel.
    provenance : mapping of str to str, optional
        Extra lines for each file's provenance comment.
    date : str, optional
        Date in the provenance comments (default today).

    Returns
    -------
    BankExport

    Raises
    ------
    ValueError
        For no controller, more than :data:`MAX_BANK`, or different sample times.
    """
    ctls = list(controllers)
    if not 1 <= len(ctls) <= MAX_BANK:
        raise ValueError(f"a bank takes 1 to {MAX_BANK} controllers, got {len(ctls)}")
    ts = {float(c.ts) for c in ctls}
    if len(ts) != 1:
        raise ValueError(f"every channel must have the same ts, got {sorted(ts)}")
    texts: list[tuple[str, str]] = []
    for k, c in enumerate(ctls):
        ex = render_c(c, single_precision=single_precision,
                      provenance={**(provenance or {}), "bank channel": str(k)}, date=date)
        texts.append((f"pfcdob_c{k}_ctl.h", _prefixed(ex.header, k)))
        texts.append((f"pfcdob_c{k}_ctl.c", _prefixed(ex.source, k)))
    real = "float" if single_precision else "double"
    n = len(ctls)
    texts.append(("pfcdob_bank.h", _bank_header(n, real, ts.pop())))
    texts.append(("pfcdob_bank.c", _bank_source(n)))
    return BankExport(channels=n, single_precision=bool(single_precision), texts=tuple(texts))


def _bank_header(n: int, real: str, ts: float) -> str:
    includes = "".join(f'#include "pfcdob_c{k}_ctl.h"\n' for k in range(n))
    members = "".join(f"    struct pfcdob_c{k}_state c{k};\n" for k in range(n))
    return f"""/*
 * pfcdob_bank.h: a bank of {n} force controllers (pfcdob.hw.c_bank), C99, no heap, no libm.
 *
 * Per sample k (every PFCDOB_BANK_TS s): read the N measurements y[], call
 * pfcdob_bank_step(&b, r, y, u), apply u[] until the next sample. Channel i runs
 * the export in pfcdob_c<i>_ctl.c (its own design); a non-finite r[i] or y[i]
 * holds that channel's last command and sets b.c<i>.fault = 1, as one channel does.
 */
#ifndef PFCDOB_BANK_H
#define PFCDOB_BANK_H

{includes}
#ifdef __cplusplus
extern "C" {{
#endif

typedef {real} pfcdob_bank_real;

#define PFCDOB_BANK_CHANNELS {n}
#define PFCDOB_BANK_TS ({ts!r})  /* sample time, s */

struct pfcdob_bank {{
{members}}};

/* Zero every channel's state (call once before the first step). */
void pfcdob_bank_init(struct pfcdob_bank *b);

/* One sample of every channel: setpoints r[], measurements y[] in, inputs u[] out. */
void pfcdob_bank_step(struct pfcdob_bank *b, const pfcdob_bank_real r[],
                      const pfcdob_bank_real y[], pfcdob_bank_real u[]);

/* Every channel at its steady operating point (bumpless): inputs u0[], measurements y0[]. */
void pfcdob_bank_reset_at(struct pfcdob_bank *b, const pfcdob_bank_real u0[],
                          const pfcdob_bank_real y0[]);

#ifdef __cplusplus
}}
#endif

#endif /* PFCDOB_BANK_H */
"""


def _bank_source(n: int) -> str:
    init = "".join(f"    pfcdob_c{k}_init(&b->c{k});\n" for k in range(n))
    step = "".join(f"    u[{k}] = pfcdob_c{k}_step(&b->c{k}, r[{k}], y[{k}]);\n"
                   for k in range(n))
    reset = "".join(f"    pfcdob_c{k}_reset_at(&b->c{k}, u0[{k}], y0[{k}]);\n" for k in range(n))
    return f"""/* pfcdob_bank.c: the entry points (pfcdob.hw.c_bank); regenerate, do not edit */
#include "pfcdob_bank.h"

void pfcdob_bank_init(struct pfcdob_bank *b)
{{
{init}}}

void pfcdob_bank_step(struct pfcdob_bank *b, const pfcdob_bank_real r[],
                      const pfcdob_bank_real y[], pfcdob_bank_real u[])
{{
{step}}}

void pfcdob_bank_reset_at(struct pfcdob_bank *b, const pfcdob_bank_real u0[],
                          const pfcdob_bank_real y0[])
{{
{reset}}}
"""
