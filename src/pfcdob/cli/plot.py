"""``pfcdob plot``: figures and metrics of a run log."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from pfcdob._jsonio import atomic_open, write_json
from pfcdob.cli import CLIError, check_output_dir, check_outputs


def register(sub: argparse._SubParsersAction) -> None:
    q = sub.add_parser("plot", help="figures and metrics of a run log",
                       description="Read a run log (pfcdob run, or a reproduce run CSV), "
                       "write RUN.png and RUN_metrics.json.")
    q.add_argument("run", help="the CSV log")
    q.add_argument("--out", default=None, metavar="DIR",
                   help="output directory (default: next to the log)")
    q.add_argument("--overwrite", action="store_true",
                   help="allow replacing an existing RUN.png or RUN_metrics.json")
    q.set_defaults(func=cmd_plot)


#: a one-channel log or a log of N channels: every option acts in both
#: (tests/test_options_act.py); an option added to plot must be placed here
USES: dict[str, set[str]] = {"a run log": {"run", "out", "overwrite"},
                             "a multi-channel log": {"run", "out", "overwrite"}}


def _flags(path: Path, n: int) -> tuple[Any, Any]:
    """``(held, faulty)`` per sample from a run log's ``action`` and ``fault`` columns (all
    False for a log without them, e.g. a simulation's CSV)."""
    import warnings

    import numpy as np

    from pfcdob._csvio import read_columns

    held, faulty = np.zeros(n, dtype=bool), np.zeros(n, dtype=bool)
    with warnings.catch_warnings():  # a cut last line: said once, by from_csv
        warnings.simplefilter("ignore")
        tab = read_columns(path, ["t"], text=("action", "fault"), empty_is_nan=True,
                           finite=False, drop_cut_last=True, min_rows=0)
    if not {"action", "fault"} <= set(tab.columns):
        return held, faulty
    m = min(n, len(tab))
    held[:m] = tab.columns["action"][:m] == "hold"
    faulty[:m] = tab.columns["fault"][:m] != ""
    return held, faulty


def _save(fig: Any, png: Path, mpath: Path, metrics: dict[str, Any], dpi: int) -> int:
    """Write the figure and the metrics (each whole or not at all), print their paths."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    with atomic_open(png, "wb") as fh:
        fig.savefig(fh, dpi=dpi, format="png")
    plt.close(fig)
    write_json(mpath, metrics)
    print(png)
    print(mpath)
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
    import numpy as np

    from pfcdob.hw.runner import read_log_header
    from pfcdob.loop import ClosedLoopResult

    path = Path(args.run)
    if not path.is_file():
        raise CLIError(f"{path}: no such file")
    from pfcdob._csvio import CSVError

    n_ch = _channels_of(path)
    if n_ch is not None:
        return _plot_channels(args, path, n_ch)
    try:
        res = ClosedLoopResult.from_csv(path, label=path.stem)
    except CSVError as exc:
        raise CLIError(str(exc)) from None
    except (ValueError, KeyError) as exc:
        raise CLIError(f"{path}: not a run log: {exc}") from None
    if len(res) < 2:
        raise CLIError(f"{path}: fewer than two samples")
    head = read_log_header(path)
    out = check_output_dir(args.out, "--out") if args.out else path.parent
    png, mpath = out / f"{path.stem}.png", out / f"{path.stem}_metrics.json"
    check_outputs({"figure": png, "metrics": mpath}, inputs={"the log": path},
                  overwrite=args.overwrite)
    held, faulty = _flags(path, len(res))
    good = np.isfinite(res.y) & np.isfinite(res.r)
    metrics: dict[str, Any] = {"samples": len(res), "valid_samples": int(good.sum()),
                               "held_samples": int(held.sum()),
                               "fault_samples": int(faulty.sum())}
    if good.sum() >= 2:
        sub = ClosedLoopResult(t=res.t[good], r=res.r[good], y=res.y[good], u=res.u[good],
                               d_hat=res.d_hat[good], prediction=res.prediction[good],
                               model_output=res.model_output[good], ts=res.ts)
        try:  # the run's verdict's numbers: held samples left out (metrics.step_metrics)
            metrics.update(sub.metrics(valid=~held[good]))
        except ValueError as exc:
            metrics["metrics_error"] = str(exc)
    for key in ("report", "model"):
        if head.get(key) is not None:
            metrics[key] = head[key]

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 1, figsize=(7, 7), sharex=True)
    res.plot(ax=axes[0], signals=("r", "y", "prediction"))
    for mask, style in ((faulty, {"marker": "x", "color": "tab:red", "label": "fault"}),
                        (held, {"marker": "o", "color": "tab:orange", "mfc": "none",
                                "label": "held (last command kept)"})):
        if mask.any():
            axes[0].plot(res.t[mask], res.y[mask], linestyle="none", ms=4, **style)
    if held.any() or faulty.any():
        axes[0].legend()
    axes[0].set_title(path.name)
    axes[1].plot(res.t, res.u, label="u")
    axes[1].set_ylabel("u [MPa]")
    axes[2].plot(res.t, res.d_hat, label="d^")
    axes[2].set_ylabel("d^ [MPa]")
    axes[2].set_xlabel("time [s]")
    for ax in axes[1:]:
        ax.grid(True, alpha=0.3)
        ax.legend()
    return _save(fig, png, mpath, metrics, dpi=110)


# ---------------------------------------------------------------------------
# a multi-channel log (pfcdob run on a multi-channel plant)
# ---------------------------------------------------------------------------
def _channels_of(path: Path) -> int | None:
    """The channels of a multi-channel run log (its header's ``"channels"``), else None."""
    from pfcdob.hw.runner import read_log_header

    try:
        config = read_log_header(path).get("config")
    except (OSError, UnicodeDecodeError):
        return None  # the one-channel reader reports what is wrong with the file
    n = config.get("channels") if isinstance(config, dict) else None
    return n if isinstance(n, int) and not isinstance(n, bool) and n >= 1 else None


def _channel_metrics(t: Any, r: Any, y: Any, valid: Any) -> dict[str, Any]:
    """One channel's metrics, chosen as :meth:`pfcdob.ClosedLoopResult.metrics` chooses:
    step metrics (held and faulty samples left out, as the run's verdict) when the
    setpoint jumps at most once, else tracking metrics."""
    import numpy as np

    from pfcdob import metrics as m

    if np.count_nonzero(np.abs(np.diff(r)) > 0) <= 1:
        return m.step_metrics(t, r, y, valid=valid)
    return m.tracking_metrics(t[valid], r[valid], y[valid], skip=0.0)


def _plot_channels(args: argparse.Namespace, path: Path, n: int) -> int:
    """RUN.png (force and command per channel) and RUN_metrics.json (per channel)."""
    import warnings

    import numpy as np

    from pfcdob._csvio import CSVError, read_columns
    from pfcdob.hw.multichannel import CHANNEL_SIGNALS
    from pfcdob.hw.runner import read_log_header

    names = ["t", *(f"{s}{i}" for s in CHANNEL_SIGNALS for i in range(n))]
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            tab = read_columns(path, names, text=("action", "fault"), empty_is_nan=True,
                               finite=False, increasing="t", drop_cut_last=True, min_rows=2,
                               rows_are="samples")
    except CSVError as exc:
        raise CLIError(str(exc)) from None
    for w in caught:
        print(f"warning: {w.message}")
    head = read_log_header(path)
    out = check_output_dir(args.out, "--out") if args.out else path.parent
    png, mpath = out / f"{path.stem}.png", out / f"{path.stem}_metrics.json"
    check_outputs({"figure": png, "metrics": mpath}, inputs={"the log": path},
                  overwrite=args.overwrite)
    col = tab.columns
    t = col["t"]
    faults = col.get("fault", np.full(len(t), "", dtype=object))
    safe = col.get("action", np.full(len(t), "", dtype=object)) == "safe"
    per: list[dict[str, Any]] = []
    for i in range(n):
        r, y = col[f"r{i}"], col[f"y{i}"]
        tag = str(i)  # the fault column lists the faulty channels as "i:kind;j:kind"
        mine = np.array([any(p.partition(":")[0] == tag for p in f.split(";"))
                         for f in faults], dtype=bool)
        held = mine | safe  # as the run's verdict: this channel's faulty and safe samples
        valid = np.isfinite(y) & ~held
        d: dict[str, Any] = {"channel": i, "samples": len(t), "valid_samples": int(valid.sum()),
                             "held_samples": int(held.sum())}
        if valid.sum() >= 2:
            try:
                d.update(_channel_metrics(t, r, y, valid))
            except ValueError as exc:
                d["metrics_error"] = str(exc)
        per.append(d)
    metrics: dict[str, Any] = {"channels": n, "samples": len(t), "per_channel": per}
    for key in ("report", "model"):
        if head.get(key) is not None:
            metrics[key] = head[key]

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(n, 2, figsize=(10, 1.9 * n + 0.8), sharex=True, squeeze=False)
    for i in range(n):
        ax, bx = axes[i]
        ax.plot(t, col[f"r{i}"], "k--", lw=1, label="r")
        ax.plot(t, col[f"y{i}"], lw=1, label="y")
        ax.set_ylabel(f"ch {i} [N]")
        bx.plot(t, col[f"u{i}"], lw=1, color="tab:green", label="u")
        bx.set_ylabel("u [MPa]")
        for a in (ax, bx):
            a.grid(True, alpha=0.3)
    axes[0, 0].legend(loc="lower right")
    axes[0, 0].set_title(path.name)
    axes[-1, 0].set_xlabel("time [s]")
    axes[-1, 1].set_xlabel("time [s]")
    return _save(fig, png, mpath, metrics, dpi=100)
