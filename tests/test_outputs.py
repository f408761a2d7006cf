"""Nothing is destroyed: outputs never replace inputs, other outputs, special files or earlier
results without --overwrite; writers never interleave (pfcdob._jsonio, pfcdob._outdir)."""

from __future__ import annotations

import json
import os
import threading
from pathlib import Path

import pytest

import pfcdob
from pfcdob._jsonio import atomic_open
from pfcdob._outdir import OutputExists, staged_output
from pfcdob.cli import main
from pfcdob.hw.runlog import RunLog
from pfcdob.modelio import load_model, save_model


def _err(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "Traceback" not in err
    return err


def _step_csv(path: Path) -> Path:
    pfcdob.step_test(pfcdob.BalloonFinger(seed=0), 0.05).to_csv(path)
    return path


def test_an_output_equal_to_an_input_or_another_output_is_refused(tmp_path, capsys):
    data = _step_csv(tmp_path / "data.csv")
    before = data.read_bytes()
    assert main(["identify", str(data), "--save", str(data)]) == 2
    assert "is the input DATA.csv" in _err(capsys) and data.read_bytes() == before
    link = tmp_path / "alias.csv"
    link.symlink_to(data)  # the same file under another name
    assert main(["identify", str(data), "--save", str(link)]) == 2
    assert data.read_bytes() == before
    _err(capsys)
    log = tmp_path / "run.csv"
    assert main(["run", "--duration", "0.2", "--no-baseline", "--quiet", "--log", str(log),
                 "--report", str(log)]) == 2
    assert "is also --log" in _err(capsys) and not log.exists()


def test_existing_outputs_are_replaced_only_with_overwrite(tmp_path, capsys):
    rec = tmp_path / "rec.csv"
    rec.write_text("keep me\n")
    assert main(["identify", "--virtual", "--save-data", str(rec)]) == 2
    assert "exists" in _err(capsys) and rec.read_text() == "keep me\n"
    assert main(["identify", "--virtual", "--save-data", str(rec), "--overwrite"]) == 0
    assert rec.read_text().startswith("t,u,y")
    capsys.readouterr()
    res = pfcdob.simulate(pfcdob.PFCDOB(pfcdob.FOPDT(52.8, 0.385, 0.068), 0.002, 0.1),
                          pfcdob.BalloonFinger(), 2.0, 0.3)
    log = res.to_csv(tmp_path / "run.csv")
    assert main(["plot", str(log)]) == 0
    capsys.readouterr()
    assert main(["plot", str(log)]) == 2  # run.png is there now
    assert "exists" in _err(capsys)
    assert main(["plot", str(log), "--overwrite"]) == 0


def test_symlinks_are_written_through_and_special_files_refused(tmp_path, capsys):
    target = tmp_path / "real.toml"
    link = tmp_path / "link.toml"
    save_model(target, pfcdob.FOPDT(1.0, 0.1, 0.01))
    link.symlink_to(target)
    save_model(link, pfcdob.FOPDT(2.0, 0.1, 0.01))
    assert link.is_symlink() and load_model(target).gain == 2.0
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    with pytest.raises(OSError, match="not a regular file"):
        save_model(fifo, pfcdob.FOPDT(2.0, 0.1, 0.01))
    assert main(["identify", "--virtual", "--save", str(fifo), "--overwrite"]) == 2
    assert "not a regular file" in _err(capsys)
    assert fifo.exists() and not fifo.is_file()


def test_concurrent_writers_of_one_file_never_interleave(tmp_path):
    path = tmp_path / "m.toml"
    errors = []

    def write(i: int) -> None:
        try:
            for _ in range(5):
                save_model(path, pfcdob.FOPDT(1.0 + i, 0.1, 0.01))
        except Exception as exc:  # pragma: no cover - the failure this test looks for
            errors.append(exc)

    threads = [threading.Thread(target=write, args=(i,)) for i in range(30)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    assert load_model(path).gain in {1.0 + i for i in range(30)}  # one whole file
    assert not list(tmp_path.glob("*.part")) and not list(tmp_path.glob(".*.part"))


def test_atomic_open_keeps_the_old_file_when_writing_fails(tmp_path):
    path = tmp_path / "x.txt"
    path.write_text("old\n")
    with pytest.raises(RuntimeError), atomic_open(path) as fh:
        fh.write("new, half")
        raise RuntimeError("the write failed")
    assert path.read_text() == "old\n" and len(list(tmp_path.iterdir())) == 1


def test_run_logs_are_exclusive(tmp_path):
    path = tmp_path / "log.csv"
    first = RunLog(path, {}, {})
    with pytest.raises(FileExistsError, match="exists"):
        RunLog(path, {}, {})
    with pytest.raises(FileExistsError, match="being written by another run"):
        RunLog(path, {}, {}, overwrite=True)  # never cuts a log in use
    first.close({})
    assert path.read_text().count("# pfcdob-run-log") == 1


def test_a_staged_directory_replaces_only_its_own_results(tmp_path):
    out = tmp_path / "out"
    with staged_output(out) as stage:
        (stage / "runs").mkdir()
        (stage / "runs" / "a.csv").write_text("a1")
        (stage / "metrics.json").write_text("{}")
    (out / "notes.txt").write_text("mine")  # not pfcdob's
    with pytest.raises(OutputExists, match="--overwrite"):
        with staged_output(out) as stage:
            pass
    with staged_output(out, overwrite=True) as stage:
        (stage / "runs").mkdir()
        (stage / "runs" / "b.csv").write_text("b2")
        (stage / "metrics.json").write_text('{"second": 1}')
    assert sorted(p.name for p in (out / "runs").iterdir()) == ["b.csv"]  # a.csv was stale
    assert (out / "notes.txt").read_text() == "mine"
    assert json.loads((out / "metrics.json").read_text()) == {"second": 1}
    assert json.loads((out / ".pfcdob-manifest.json").read_text())["files"] == [
        "metrics.json", "runs/b.csv"]
    with pytest.raises(KeyboardInterrupt):
        with staged_output(out, overwrite=True) as stage:
            (stage / "metrics.json").write_text('{"third": 1}')
            raise KeyboardInterrupt
    assert json.loads((out / "metrics.json").read_text()) == {"second": 1}
    assert json.loads(Path(f"{out}.interrupted", "metrics.json").read_text()) == {"third": 1}
    assert not [p for p in (*tmp_path.iterdir(), *out.iterdir()) if ".staging-" in p.name]


def test_concurrent_runs_into_one_directory_one_wins_the_others_refuse_at_once(tmp_path):
    """8 writers at once: the first holds the directory's run lock for its whole run, the
    others refuse at once (one line naming the holder's process); one whole result."""
    out = tmp_path / "out"
    inside, release = threading.Event(), threading.Event()
    refused: list[str] = []

    def run(i: int) -> None:
        try:
            with staged_output(out, overwrite=True) as stage:
                inside.set()
                for j in range(20):
                    (stage / f"f{j}.txt").write_text(str(i))
                assert release.wait(60)
        except OutputExists as exc:
            refused.append(str(exc))

    first = threading.Thread(target=run, args=(0,))
    first.start()
    assert inside.wait(60)
    others = [threading.Thread(target=run, args=(i,)) for i in range(1, 8)]
    for t in others:
        t.start()
    for t in others:
        t.join(60)  # at once: they never wait for the first
    assert len(refused) == 7 and all(
        f"process {os.getpid()}) is writing its results there now" in m and "\n" not in m
        for m in refused), refused
    release.set()
    first.join(60)
    assert {(out / f"f{j}.txt").read_text() for j in range(20)} == {"0"}
    with staged_output(out, overwrite=True) as stage:  # released at the end: next run
        (stage / "f0.txt").write_text("next")
    assert (out / "f0.txt").read_text() == "next"


def test_two_reproduce_into_one_out_at_once_one_refuses_in_one_line(tmp_path):
    """The class's example, as two processes: the second refuses at once, exit 2."""
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "rep"
    argv = [sys.executable, "-c", "import sys; from pfcdob.cli import main; "
            "sys.exit(main(sys.argv[1:]))", "reproduce", "--quick", "--references", "1",
            "--no-pid", "--population", "0", "--out", str(out)]
    first = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                             text=True)
    try:
        end = time.monotonic() + 120  # its staging directory: it holds the lock
        while not list(out.glob(f".pfcdob-staging-{first.pid}-*")):
            assert first.poll() is None and time.monotonic() < end, first.stderr.read()
            time.sleep(0.02)
        # the first stopped while it holds the directory (whatever the machine's load, it
        # cannot finish meanwhile): the second must refuse, not wait
        os.kill(first.pid, signal.SIGSTOP)
        try:
            second = subprocess.run(argv, capture_output=True, text=True, timeout=120)
        finally:
            os.kill(first.pid, signal.SIGCONT)
        err = second.stderr.strip()
        assert second.returncode == 2 and "\n" not in err, err
        assert f"another pfcdob run (process {first.pid})" in err, err
        # (the lock's release when a run ends: the threaded test above)
    finally:
        if first.poll() is None:
            first.kill()
            first.wait()
        first.stderr.close()


@pytest.mark.slow
def test_reproduce_refuses_a_reused_out_without_overwrite(tmp_path, capsys):
    out = tmp_path / "rep"
    args = ["reproduce", "--quick", "--references", "1", "--no-pid", "--population", "0",
            "--out", str(out)]
    assert main(args) == 0
    capsys.readouterr()
    first = (out / "metrics.json").read_bytes()
    assert main([*args, "--seed", "5"]) == 2
    assert "already holds results" in _err(capsys)
    assert (out / "metrics.json").read_bytes() == first
    assert main([*args, "--seed", "5", "--references", "2", "--overwrite"]) == 0
    runs = sorted(p.name for p in (out / "runs").glob("step_*.csv"))
    assert runs and all(n.startswith("step_2") for n in runs)  # no stale step_1 runs


def test_a_commit_that_cannot_finish_does_not_start(tmp_path):
    """Something in the way (a user's folder where a result file goes, a user's file where a
    results folder goes): refused before anything is moved or removed."""
    out = tmp_path / "out"
    with staged_output(out) as stage:
        (stage / "old.json").write_text("old")
    (out / "report.html").mkdir()  # the user's folder, named like a result
    with pytest.raises(OutputExists, match=r"report\.html is a folder"):
        with staged_output(out, overwrite=True) as stage:
            (stage / "report.html").write_text("new")
    assert (out / "old.json").read_text() == "old" and (out / "report.html").is_dir()
    (out / "runs").write_text("a user's file")
    with pytest.raises(OutputExists, match="runs is a file"):
        with staged_output(out, overwrite=True) as stage:
            (stage / "runs").mkdir()
            (stage / "runs" / "a.csv").write_text("a")
    assert (out / "old.json").read_text() == "old" and (out / "runs").read_text()


def test_a_foreign_manifest_cannot_reach_outside_the_directory(tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("keep")
    out = tmp_path / "out"
    out.mkdir()
    (out / ".pfcdob-manifest.json").write_text(json.dumps(
        {"files": [str(victim), "../victim.txt", "ok.txt"]}))
    (out / "ok.txt").write_text("old result")
    with staged_output(out, overwrite=True) as stage:
        (stage / "new.txt").write_text("new")
    assert victim.read_text() == "keep" and not (out / "ok.txt").exists()


def test_out_dot_and_a_symlinked_out(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(KeyboardInterrupt):
        with staged_output(".") as stage:
            (stage / "a.txt").write_text("half")
            raise KeyboardInterrupt
    assert Path(f"{tmp_path}.interrupted", "a.txt").read_text() == "half"
    real = tmp_path / "real"
    real.mkdir()
    link = tmp_path / "link"
    link.symlink_to(real)
    with staged_output(link) as stage:
        (stage / "r.txt").write_text("r")
    assert link.is_symlink() and (real / "r.txt").read_text() == "r"


def test_declared_outputs_the_run_did_not_write_are_removed(tmp_path):
    """A tune that verified nothing leaves no design.toml behind, even one pfcdob's
    manifest does not list (written by hand, or by an older version)."""
    out = tmp_path / "tuned"
    out.mkdir()
    (out / "design.toml").write_text("an old design")
    with staged_output(out, overwrite=True, names=("design.toml", "tune.json")) as stage:
        (stage / "tune.json").write_text("{}")
    assert not (out / "design.toml").exists() and (out / "tune.json").exists()
