"""The promised refusal of a paced record that read too few samples (a busy machine
skips deadlines: more than 10 % of the samples unread is refused in one line, with the
count and why), as the tests that run one beside busy processes accept it."""

from __future__ import annotations

import re

from pfcdob.identify import UNREAD_WHY

#: a line of the command's own warnings (a busy machine can also pause the record, or
#: let a served plant free-run: each said in a warning before the refusal)
WARNING = re.compile(r"^(pfcdob [\w-]+: )?warning: ")


def assert_refused_as_unread(err: str, n: int, what: str = "step test") -> None:
    """``err`` ends in that one error line for a record of ``n`` samples (fewer than 90 %
    read), ``what`` naming the record; any line before it is one of the command's
    warnings."""
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    m = re.search(rf"{re.escape(what)}: only (\d+) of {n} samples read "
                  rf"{re.escape(UNREAD_WHY)}$", lines[-1]) if lines else None
    assert m and int(m.group(1)) < 0.9 * n, err
    assert all(WARNING.match(ln) for ln in lines[:-1]), err
