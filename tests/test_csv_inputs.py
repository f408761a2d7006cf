"""Every CSV pfcdob reads goes through one reader (pfcdob._csvio) with one set of rules.

Generated over the readers (step tests, frequency responses, run logs) and over the
commands that read them: the same data in any allowed spelling (a byte-order mark, CRLF,
comments and blank lines, spaces around names, columns reordered, extra columns) reads
the same; a bad row is one line naming its line as an editor counts; a record whose
time does not increase (two runs in one file) is refused where it is read.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

import pfcdob
from pfcdob._csvio import CSVError, read_columns
from pfcdob.cli import CLIError, main
from pfcdob.cli.identify import read_step_csv
from pfcdob.cli.tune import read_freq_csv
from pfcdob.robustness import discrete_response

TS = 0.002
MODEL = pfcdob.FOPDT(50.0, 0.4, 0.06)


def _step_rows() -> tuple[list[str], list[list[str]]]:
    t = np.arange(1500) * TS
    u = np.where(t > 0.5, 0.05, 0.0)
    plant = pfcdob.LTIPlant(MODEL, TS)
    y = [plant.step(v) for v in u]
    return ["t", "u", "y"], [[repr(float(a)), repr(float(b)), repr(float(c))]
                             for a, b, c in zip(t, u, y, strict=True)]


def _freq_rows() -> tuple[list[str], list[list[str]]]:
    f = np.geomspace(0.5, 50.0, 12)
    rows = []
    for force in (1.0, 2.0):
        g = discrete_response(MODEL.rounded(TS), TS, f)
        rows += [[repr(force), repr(float(a)), repr(float(v.real)), repr(float(v.imag))]
                 for a, v in zip(f, g, strict=True)]
    return ["force", "freq_hz", "re", "im"], rows


def _log_rows() -> tuple[list[str], list[list[str]]]:
    res = pfcdob.simulate(pfcdob.PFCDOB(MODEL, TS, 0.1), pfcdob.LTIPlant(MODEL, TS),
                          pfcdob.Step(1.0, t0=0.1), 1.0)
    return list(pfcdob.loop.SIGNALS), [[repr(float(v)) for v in row]
                                       for row in res.to_array().tolist()]


def _read_step(path):
    return np.column_stack(read_step_csv(path))


def _read_freq(path):
    forces, f, G = read_freq_csv(path)
    return np.concatenate([forces, f, G.real.ravel(), G.imag.ravel()])


def _read_log(path):
    return pfcdob.ClosedLoopResult.from_csv(path).to_array()


READERS = {"step test": (_step_rows, _read_step), "frequency response": (_freq_rows, _read_freq),
           "run log": (_log_rows, _read_log)}


def _write(path, header, rows, *, bom=False, eol="\n", comments=False, spaced=False,
           reorder=False, extra=False):
    cols = list(range(len(header)))
    if reorder:
        cols = cols[::-1]
    head = [(f"  {header[j]} " if spaced else header[j]) for j in cols]
    body = [[r[j] for j in cols if j < len(r)] for r in rows]
    if extra:
        head.append("note")
        body = [[*r, "x"] for r in body]
    lines = []
    if comments:
        lines += ["# a comment before the header", ""]
    lines.append(",".join(head))
    for i, r in enumerate(body):
        lines.append(",".join(r))
        if comments and i == 3:
            lines += ["# a comment between rows", "   "]
    text = eol.join(lines) + eol
    path.write_bytes(("\ufeff" if bom else "").encode() + text.encode())
    return path


SPELLINGS = {"bom": {"bom": True}, "crlf": {"eol": "\r\n"}, "comments": {"comments": True},
             "spaced names": {"spaced": True}, "reordered": {"reorder": True},
             "extra column": {"extra": True},
             "all at once": {"bom": True, "eol": "\r\n", "comments": True, "spaced": True,
                             "reorder": True, "extra": True}}


@pytest.mark.parametrize("spelling", SPELLINGS)
@pytest.mark.parametrize("kind", READERS)
def test_every_allowed_spelling_reads_the_same(tmp_path, kind, spelling):
    make, read = READERS[kind]
    header, rows = make()
    want = read(_write(tmp_path / "plain.csv", header, rows))
    got = read(_write(tmp_path / "x.csv", header, rows, **SPELLINGS[spelling]))
    np.testing.assert_array_equal(got, want)


def _errors(kind, read, path):
    try:
        read(path)
    except (CSVError, CLIError) as exc:
        msg = str(exc)
        assert "\n" not in msg and str(path) in msg, msg
        return msg
    raise AssertionError(f"{kind}: {path.name} was read")


# (what is wrong, how the rows are changed, the message's words); the bad row is the
# fifth data row, line 6 of the file (the header is line 1)
BAD = {
    "not a number": (lambda r: [*r[:4], [r[4][0], "abc", *r[4][2:]], *r[5:]],
                     "line 6: column"),
    "short row": (lambda r: [*r[:4], r[4][:-1], *r[5:]], "line 6: malformed row"),
    "time back": (lambda r: [*r[:4], [r[0][0], *r[4][1:]], *r[5:]], "line 6:"),
}


# a frequency response has no time column: "time back" is for the records in time
CASES = [(k, b) for k in READERS for b in BAD if not (b == "time back"
                                                       and k == "frequency response")]


@pytest.mark.parametrize("kind, bad", CASES)
def test_a_bad_row_is_one_line_naming_its_line(tmp_path, kind, bad):
    make, read = READERS[kind]
    header, rows = make()
    change, words = BAD[bad]
    msg = _errors(kind, read, _write(tmp_path / "bad.csv", header, change(rows),
                                     bom=True, eol="\r\n"))
    assert words in msg, msg
    if bad == "time back":
        assert "time" in msg and "one run per file" in msg, msg


def test_a_non_finite_value_is_refused_where_the_format_needs_finite_ones(tmp_path):
    header, rows = _step_rows()
    rows[4][2] = "inf"
    assert "line 6: column 'y': non-finite" in _errors("step", _read_step, _write(
        tmp_path / "s.csv", header, rows))
    header, rows = _freq_rows()
    rows[4][2] = "nan"
    assert "line 6: column 're': non-finite" in _errors("freq", _read_freq, _write(
        tmp_path / "f.csv", header, rows))
    # a run log's nan is a missing value (a held sample, no prediction)
    header, rows = _log_rows()
    rows[4][2] = "nan"
    assert math.isnan(_read_log(_write(tmp_path / "l.csv", header, rows))[4][2])


def test_a_log_of_two_runs_is_refused_by_plot_with_its_line(tmp_path, capsys):
    """The class's example: `pfcdob plot` on a log whose time goes back to 0 half-way."""
    header, rows = _log_rows()
    log = _write(tmp_path / "two.csv", header, rows + rows)
    assert main(["plot", str(log)]) == 2
    err = capsys.readouterr().err.strip()
    assert f"line {len(rows) + 2}: decreasing time" in err and "\n" not in err, err


def test_every_command_that_reads_a_csv_takes_a_byte_order_mark(tmp_path, capsys):
    """identify DATA.csv, tune --step-csv/--freq-csv, analyze --plant-frf, plot LOG: each
    with a BOM and CRLF, as a spreadsheet saves them."""
    header, rows = _step_rows()
    step = _write(tmp_path / "step.csv", header, rows, bom=True, eol="\r\n")
    header, rows = _freq_rows()
    freq = _write(tmp_path / "freq.csv", header, rows, bom=True, eol="\r\n")
    header, rows = _log_rows()
    log = _write(tmp_path / "log.csv", header, rows, bom=True, eol="\r\n")
    assert main(["identify", str(step), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["model"]["gain"] == pytest.approx(MODEL.gain,
                                                                         rel=1e-3)
    assert main(["tune", "--step-csv", str(step), "--freq-csv", str(freq), "--u-min", "-0.4",
                 "--u-max", "0.2", "--force", "1,2", "--out", str(tmp_path / "t"),
                 "--no-progress"]) == 0
    err = capsys.readouterr().err
    assert "freq.csv" not in err and "step.csv" not in err, err
    from pfcdob.modelio import save_model

    save_model(tmp_path / "m.toml", MODEL)
    assert main(["analyze", "--model", str(tmp_path / "m.toml"), "--tclrt", "0.1",
                 "--plant-frf", str(freq), "--out", str(tmp_path / "a")]) == 0
    capsys.readouterr()
    assert main(["plot", str(log), "--out", str(tmp_path)]) == 0


def test_the_reader_alone():
    """Cases no format above exercises: no header, a missing or doubled column, an empty
    field, a cut last row dropped only where allowed, a directory, non-UTF-8 bytes."""
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "x.csv"
        cases = [("", "empty file"), ("# only\n\n", "empty file"),
                 ("a,b\n1,2\n", "missing column(s) 't'"),
                 ("t,t,y\n1,2,3\n", "column 't' appears more than once"),
                 ("t,y\n1,\n", "line 2: column 'y': empty")]
        for text, words in cases:
            p.write_text(text)
            with pytest.raises(CSVError, match=words.replace("(", r"\(").replace(")", r"\)")):
                read_columns(p, ["t", "y"])
        p.write_text("t,y\n0,1\n1,2\n2")  # a cut last row
        with pytest.raises(CSVError, match="line 4: malformed row"):
            read_columns(p, ["t", "y"])
        with pytest.warns(UserWarning, match="dropped a malformed last line"):
            assert len(read_columns(p, ["t", "y"], drop_cut_last=True)) == 2
        with pytest.raises(CSVError, match="is a directory"):
            read_columns(Path(d), ["t"])
        p.write_bytes(b"t,y\n\xff\xfe1,2\n")
        with pytest.raises(CSVError, match="not a text CSV file"):
            read_columns(p, ["t", "y"])
