"""The promised refusal of a paced record that read too few samples (a busy machine
skips deadlines: more than 10 % of the samples unread is refused in one line, with the
count and why), as the tests that run one beside busy processes accept it."""

from __future__ import annotations

import re

from pfcdob.identify import UNREAD_WHY

#: a line of the command's own warnings (a busy machine can also pause the record, or
#: let a served plant free-run: each said in a warning before the refusal)
WARNING = re.compile(r"^(pfcdob [\w-]+: )?warning: ")


def assert_refused_as_unread(err: str, n: int | None, what: str = "step test") -> None:
    """``err`` ends in that one error line for a record of ``n`` samples (fewer than 90 %
    read; None: any number), ``what`` naming the record; any line before it is one of
    the command's warnings."""
    line = error_line(err)
    count = r"\d+" if n is None else str(n)
    m = re.search(rf"{re.escape(what)}: only (\d+) of ({count}) samples read "
                  rf"{re.escape(UNREAD_WHY)}$", line)
    assert m and int(m.group(1)) < 0.9 * int(m.group(2)), err


def error_line(err: str) -> str:
    """The one error line that ends ``err``; any line before it must be one of the
    command's warnings (a busy machine's pauses, a served plant's free runs)."""
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert lines and all(WARNING.match(ln) for ln in lines[:-1]), err
    return lines[-1]
