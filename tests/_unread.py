"""The promised refusal of a paced step test that read too few samples (a busy machine
skips deadlines: more than 10 % of the samples unread is refused in one line, with the
count and why), as the tests that run one beside busy processes accept it."""

from __future__ import annotations

import re

from pfcdob.identify import UNREAD_WHY


def assert_refused_as_unread(err: str, n: int) -> None:
    """``err`` is that one line for a record of ``n`` samples (fewer than 90 % read)."""
    line = err.strip()
    m = re.search(rf"step test: only (\d+) of {n} samples read {re.escape(UNREAD_WHY)}$",
                  line)
    assert m and "\n" not in line and int(m.group(1)) < 0.9 * n, err
