"""A model map per channel of a hand: the bank file, the staircases, the scheduled run.

Independent truth: an uncoupled hand's channel staircase is that finger's own
``staircase_test``; a run's logged commands are those of a bank built from the file's
maps, stepped on the logged setpoints and measurements."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

import pfcdob
from _unread import assert_refused_as_unread, error_line
from pfcdob.cli import main
from pfcdob.hand import Hand
from pfcdob.hand.experiment import staircase_channels
from pfcdob.modelio import ModelFileError, dumps_model_bank, load_model_bank
from pfcdob.staircase import identify_staircase, staircase_test

LEVELS = (0.02, 0.04, 0.06, 0.08)


def _map(k: float) -> pfcdob.ModelMap:
    return pfcdob.ModelMap([0.6, 1.8, 3.1], [pfcdob.FOPDT(k, 0.45, 0.066),
                                             pfcdob.FOPDT(k - 5.0, 0.43, 0.062),
                                             pfcdob.FOPDT(k - 10.0, 0.41, 0.06)])


def test_a_bank_file_holds_a_map_per_channel_and_reads_back_exactly(tmp_path):
    models = [_map(58.5), pfcdob.FOPDT(52.8, 0.385, 0.068), _map(60.1)]
    coupling = [[{"channel": 1, "peak": -0.09, "time": 2.9}], [], []]
    f = tmp_path / "bank.toml"
    f.write_text(dumps_model_bank(models, coupling, source={"data": "test"}))
    back, cpl = load_model_bank(f)
    assert back == models and cpl == coupling  # floats written by repr: exact


@pytest.mark.parametrize("text, message", [
    ("[[channel]]\ngain = 50.0\n[[channel.level]]\nforce = 1.0\ngain = 50.0\n"
     "time_constant = 0.4\ndelay = 0.06\n", r"channel\[0\]\.gain: a channel holds one model"),
    ("[[channel]]\n[[channel.level]]\nforce = 1.0\ngain = 50.0\ntime_constant = -0.4\n"
     "delay = 0.06\n", r"channel\[0\]\.level\[0\]: .*time_constant"),
    ("[[channel]]\n[[channel.level]]\nforce = 1.0\ngain = 50.0\ntime_constant = 0.4\n"
     "delay = 0.06\nspeed = 2\n", r"channel\[0\]\.level\[0\]\.speed: unknown field"),
    ("[[channel]]\nlevel = []\n", r"channel\[0\]\.level: missing"),
    ("[[channel]]\n[[channel.level]]\nforce = 2.0\ngain = 50.0\ntime_constant = 0.4\n"
     "delay = 0.06\n[[channel.level]]\nforce = 1.0\ngain = 50.0\ntime_constant = 0.4\n"
     "delay = 0.06\n", r"channel\[0\]\.level: .*increasing"),
])
def test_a_bad_channel_map_is_one_error_naming_its_field(tmp_path, text, message):
    f = tmp_path / "bank.toml"
    f.write_text('format = "pfcdob-model-bank"\nversion = 1\n\n' + text)
    with pytest.raises(ModelFileError, match=message):
        load_model_bank(f)


def test_a_channels_staircase_on_an_uncoupled_hand_is_that_finger_alone():
    """The others at rest at input 0 and no supply coupling: channel j's record is the
    staircase of finger j alone (its own parameters and noise), bit for bit."""
    hand = Hand(3, seed=4, coupled=False)
    records = staircase_channels(hand, LEVELS, held=0.0, hold=1.0)
    for j, (p, seed) in enumerate(zip(hand.params, hand.seeds, strict=True)):
        alone = staircase_test(pfcdob.BalloonFinger(p, seed=seed), LEVELS, hold=1.0)
        assert np.array_equal(records[j].u, alone.u), j
        assert np.array_equal(records[j].y, alone.y), j
        assert np.array_equal(records[j].t, alone.t), j
    with pytest.raises(ValueError, match="level"):
        staircase_channels(hand, (0.02, 0.9), held=0.0)  # beyond the fingers' range


def test_each_channels_record_is_handed_over_before_the_next_channel_moves():
    """``each(j, record)`` sees channel j's record (the one returned) before channel j + 1
    leaves input 0; an exception it raises ends the experiment there."""
    hand = Hand(3, seed=4)
    sent = []
    step = hand.step
    hand.step = lambda u: (sent.append(np.array(u, dtype=float)), step(u))[1]
    seen = []

    def each(j, d):
        seen.append((j, len(sent), d))
        if j == 1:
            raise RuntimeError("stop")

    with pytest.raises(RuntimeError, match="stop"):
        staircase_channels(hand, LEVELS, held=0.0, hold=1.0, each=each)
    assert [j for j, _, _ in seen] == [0, 1]
    u = np.array(sent)
    n0 = seen[0][1]  # the samples sent when channel 0's record was handed over
    assert np.all(u[:n0, 1:] == 0.0) and np.any(u[:n0, 0] > 0.0)  # channel 0's staircase
    assert np.all(u[n0:, 0] == 0.0) and np.all(u[:, 2] == 0.0)  # channel 2 never moved
    again = staircase_channels(Hand(3, seed=4), LEVELS, held=0.0, hold=1.0)
    assert np.array_equal(seen[0][2].y, again[0].y)  # the record handed over is the one


def test_a_channel_whose_staircase_fails_its_fit_stops_the_others_on_a_paced_plant(capsys):
    """On a paced plant (the in-process hand, in real time) a hold too short for channel
    0's fit is said after channel 0's staircase, not after every channel's: one line. A
    machine too busy to read 90 % of channel 0's samples is refused first, at channel 0
    too (the rule every paced experiment keeps)."""
    rc = main(["identify", "--plant", "virtual-hand:3", "--channels", "3", "--staircase",
               "0.03,0.06", "--hold", "0.3", "--no-progress"])
    err = error_line(capsys.readouterr().err)  # after any of a busy machine's warnings
    assert rc == 2, err
    if "samples read" in err:
        assert "channel 0's staircase: only" in err, err
        return
    assert err.startswith("pfcdob identify: error: channel 0: step 1 (0 -> 0.03): the hold")
    assert err.endswith("(channels 1 to 2 not run)")


def test_identify_saves_a_map_per_channel_and_run_schedules_each_on_its_own(tmp_path,
                                                                             capsys):
    bank = tmp_path / "maps.toml"
    assert main(["identify", "--staircase", ",".join(map(str, LEVELS)), "--virtual",
                 "--channels", "2", "--hold", "2", "--save", str(bank)]) == 0
    out = capsys.readouterr().out
    assert "channel 0: a map of 4 levels" in out and "model bank of maps written" in out
    maps, _ = load_model_bank(bank)
    # each channel's map is identify_staircase of that channel's own staircase
    hand = Hand(2, seed=0)
    for j, rec in enumerate(staircase_channels(hand, LEVELS, held=0.0, hold=2.0)):
        assert maps[j] == identify_staircase(rec.t, rec.u, rec.y).model_map(), j
    assert maps[0] != maps[1]  # two fingers, two maps
    log = tmp_path / "run.csv"
    code = main(["run", "--plant", "virtual-hand:2", "--model", str(bank), "--schedule",
                 "measurement", "--duration", "1", "--reference", "step:1:0.2",
                 "--reference", "step:2.5:0.2", "--no-bumpless", "--no-baseline",
                 "--no-status", "--log", str(log)])
    said = "".join(capsys.readouterr())
    assert code in (0, 1) and "each channel scheduled on the measurement over its own map" \
        in said
    # the logged commands are those of a bank of the file's maps on the logged r and y
    head = {h.split(":", 1)[0]: h.split(":", 1)[1] for h in
            (line[2:] for line in log.read_text().splitlines() if line.startswith("# "))
            if ":" in h}
    cfg = json.loads(head["config"])
    assert json.loads(head["model"])["maps"] == [m.to_dict() for m in maps]
    ctl = pfcdob.ControllerBank([
        pfcdob.PFCDOB(m, 0.002, cfg["tclrt"], cutoff_hz=cfg["cutoff_hz"],
                      schedule="measurement", u_min=cfg["run"]["u_min"],
                      u_max=cfg["run"]["u_max"]) for m in maps])
    rows = list(csv.DictReader(line for line in log.read_text().splitlines()
                               if not line.startswith("#")))
    assert len(rows) > 100 and all(r["action"] == "control" for r in rows)
    for r in rows:
        u = ctl.step(np.array([float(r["r0"]), float(r["r1"])]),
                     np.array([float(r["y0"]), float(r["y1"])]))
        assert [float(r["u0"]), float(r["u1"])] == u.tolist(), r["k"]


def _maps_of(records):
    return [identify_staircase(r.t, r.u, r.y).model_map() for r in records]


@pytest.mark.slow
@pytest.mark.parametrize("serve_plant", [["--free-run-after", "60", "--channels", "2"]],
                         indirect=True)
def test_a_served_hands_staircases_over_udp_are_the_in_process_hands(serve_plant, tmp_path,
                                                                      capsys):
    """Lock-step (the served hand steps once per command frame): with every sample read,
    the maps over UDP are those the same staircases give on the in-process hand (exactly).
    A busy machine's unread samples are left out (at most 10 %): a level's fit then moves
    by about its standard error (a 0.02 MPa step gives about 1 N in 0.01 N noise over
    400 samples: a gain error near 0.1 %), so 2 % bounds it; more than 10 % unread is
    refused in one line with the count."""
    from pfcdob.hw.multichannel import VirtualHandBackend, virtual_hand
    from pfcdob.hw.steptest import PacedHand

    _, port = serve_plant
    bank = tmp_path / "udp.toml"
    # two levels (four steps) of 2 s, each long enough to settle (4 T + L is about 1.9
    # s): 18 s of plant time for the two channels
    rc = main(["identify", "--staircase", "0.03,0.06", "--plant",
               f"udp://127.0.0.1:{port}", "--channels", "2", "--u-min", "-0.3", "--u-max",
               "0.1", "--hold", "2", "--save", str(bank), "--no-progress"])
    out, err = capsys.readouterr()
    if rc == 2:
        assert_refused_as_unread(err, None, "staircase")
        assert not bank.exists()
        return
    assert rc == 0, err
    assert "staircases on udp://" in out and "model bank of maps written" in out
    got, _ = load_model_bank(bank)

    class Clock:  # moves when slept on, and by a microsecond a reading (a spin ends)
        t = 100.0

        def __call__(self):
            self.t += 1e-6
            return self.t

        def sleep(self, s):
            self.t += max(s, 0.0)

    clk = Clock()
    ref = _maps_of(staircase_channels(
        PacedHand(VirtualHandBackend(virtual_hand(2)), 0.002, clock=clk, sleep=clk.sleep),
        (0.03, 0.06), held=[0.0, 0.0], hold=2.0))
    for g, r in zip(got, ref, strict=True):
        assert g.forces == pytest.approx(r.forces, rel=0.02)
        assert [m.gain for m in g.models] == pytest.approx([m.gain for m in r.models],
                                                            rel=0.02)


def test_a_bank_given_where_one_model_is_read_says_what_it_is(tmp_path, capsys):
    bank = tmp_path / "bank.toml"
    bank.write_text(dumps_model_bank([_map(58.5), _map(60.1)]))
    assert main(["run", "--plant", "virtual", "--model", str(bank), "--duration", "0.1",
                 "--log", str(tmp_path / "x.csv")]) == 2  # a one-channel plant
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "a model per channel of a hand" in err, err
    # export-c takes it as a bank export (tests/test_c_bank.py checks its C)
    assert main(["export-c", "--model", str(bank), "--tclrt", "0.1", "--out",
                 str(tmp_path / "c")]) == 0
    assert "PFCDOB_BANK_CHANNELS 2" in (tmp_path / "c" / "pfcdob_bank.h").read_text()
