"""Every output file of every command is checked where it enters, by one helper
(pfcdob.cli.check_outputs): a directory, a name ending in /, or the same path as another
output (or the run's control socket) is one line naming the real cause, exit 2, before
any work. Generated over the commands' output-file options."""

from __future__ import annotations

import pytest

import pfcdob
from pfcdob.cli import main
from pfcdob.modelio import save_model


def _argv(tmp_path, command: str) -> list[str]:
    m = tmp_path / "m.toml"
    if not m.exists():
        save_model(m, pfcdob.FOPDT(52.8, 0.385, 0.068))
    return {"identify": ["identify", "--virtual"],
            "export-c": ["export-c", "--model", str(m), "--tclrt", "0.1", "--out",
                         str(tmp_path / "c")],
            "run": ["run", "--plant", "virtual", "--duration", "0.1", "--no-baseline",
                    "--quiet", "--no-status", "--log", str(tmp_path / "run.csv")]}[command]


# (command, option, another output option of the same command or None)
OUTPUTS = [("identify", "--save", "--plot"), ("identify", "--save-data", "--save"),
           ("identify", "--plot", "--save-data"), ("export-c", "--save-design", None),
           ("run", "--report", "--log"), ("run", "--log", "--report"),
           ("run", "--control", "--log")]


def _one_line(capsys) -> str:
    cap = capsys.readouterr()
    err = cap.err.strip()
    assert "\n" not in err and "Traceback" not in err, err
    return err


@pytest.mark.parametrize("command, option, other", OUTPUTS,
                         ids=[f"{c} {o}" for c, o, _ in OUTPUTS])
def test_an_output_path_that_cannot_be_the_file_says_why(tmp_path, capsys, command, option,
                                                          other):
    base = _argv(tmp_path, command)
    if option == "--log":
        base = base[:-2]
    if option != "--control":  # a socket path: the runner's own, checked for clashes
        d = tmp_path / "adir"
        d.mkdir(exist_ok=True)
        assert main([*base, option, str(d)]) == 2
        assert "is a directory, expected a file" in _one_line(capsys)
        assert main([*base, option, str(tmp_path / "newdir") + "/"]) == 2
        assert "ends in /" in _one_line(capsys)
    if other is not None:
        same = str(tmp_path / "same.x")
        argv = [*base, option, same, other, same]
        if other == "--log" and "--log" in base:
            argv = [*base[:-2], option, same, other, same]
        assert main(argv) == 2
        err = _one_line(capsys)
        assert "same.x is also" in err and "choose another name" in err, err
    assert not (tmp_path / "newdir").exists()


def test_an_existing_log_is_refused_without_overwrite(tmp_path, capsys):
    log = tmp_path / "run.csv"
    log.write_text("a user's file\n")
    argv = _argv(tmp_path, "run")
    assert main(argv) == 2
    assert "run.csv exists" in _one_line(capsys) and log.read_text() == "a user's file\n"
