"""``pfcdob studio``: design PFC+DOB by looking, and watch a run live, in the browser.

    pfcdob studio                       # the virtual finger's identified model
    pfcdob studio --design T/design.toml --open
    pfcdob studio --host 0.0.0.0 --port 8765   # a token is generated and printed

Serves :mod:`pfcdob.studio.app` on uvicorn; prints ``studio: http://HOST:PORT/...``
once it listens. Needs ``pip install 'pfcdob[studio]'``. See docs/studio.md.
"""

from __future__ import annotations

import argparse
import secrets
import socket
from typing import Any

from pfcdob.cli import CLIError

LOCAL_HOSTS = ("127.0.0.1", "localhost", "::1")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "studio", help="design PFC+DOB and watch a run, in the browser",
        description="A local web app: tune T_CLRT and the Q cutoff against the virtual "
        "finger with live plots and metrics, export the design and its C, and watch a "
        "pfcdob run (--control) live with a safe-stop button.")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--model", metavar="FILE.toml", help="start from this model file")
    src.add_argument("--design", metavar="FILE.toml", help="start from this design file")
    src.add_argument("--virtual", action="store_true",
                     help="the model identified on the virtual finger (the default)")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to listen on (default 127.0.0.1; any other needs a token)")
    p.add_argument("--port", type=int, default=8765, help="port (0: a free one)")
    p.add_argument("--token", default=None,
                   help="access token (generated when --host is not local)")
    p.add_argument("--open", action="store_true", help="open the page in a browser")
    p.set_defaults(func=cmd_studio)


#: where the studio starts (one of the three), and the server's options, which act with
#: each (tests/test_options_act.py); an option added to studio must be placed here
_SERVER = {"host", "port", "token", "open"}
USES: dict[str, set[str]] = {"--model": {"model"} | _SERVER, "--design": {"design"} | _SERVER,
                             "--virtual": {"virtual"} | _SERVER}


def _studio(args: argparse.Namespace) -> Any:
    """The :class:`pfcdob.studio.compute.Studio` of the chosen model or design."""
    import dataclasses

    from pfcdob.modelio import ModelFileError, load_design, load_model
    from pfcdob.models import ModelMap
    from pfcdob.paper.config import ExperimentConfig
    from pfcdob.studio.compute import Studio

    cfg = ExperimentConfig()
    try:
        if args.design:
            d = load_design(args.design)
            if d.scheduled:
                raise CLIError(f"--design {args.design}: the studio designs from one model, "
                               "and this design is scheduled over a model map (run it with "
                               "pfcdob run --design, or give --model with one model)")
            if isinstance(d.model, ModelMap):
                d = dataclasses.replace(d, model=d.model.models[0])
            cfg = dataclasses.replace(cfg, ts=d.ts, tclrt=d.tclrt, cutoff_hz=d.cutoff_hz)
            return Studio(d.model, cfg, dob=d.dob, u_min=d.u_min, u_max=d.u_max,
                          source=f"design file {args.design}")
        if args.model:
            return Studio(load_model(args.model), cfg, source=f"model file {args.model}")
    except (ModelFileError, ValueError) as exc:
        raise CLIError(str(exc)) from None
    from pfcdob.identify import fit_fopdt, step_test

    plant = cfg.make_plant()
    data = step_test(plant, cfg.identification_amplitude,
                     duration=cfg.identification_duration, t_step=cfg.identification_t_step)
    fit = fit_fopdt(data.t, data.u, data.y, u_limits=(plant.u_min, plant.u_max))
    return Studio(fit.rounded_model(cfg.ts), cfg,
                  source="identified on the virtual finger (its step test)")


def _listen(host: str, port: int) -> socket.socket:
    if not 0 <= port <= 65535:
        raise CLIError(f"--port must be in 0..65535, got {port}")
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except socket.gaierror as exc:
        raise CLIError(f"--host {host}: {exc.strerror}") from None
    family, _, _, _, addr = infos[0]
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind(addr)
    except OSError as exc:
        sock.close()
        raise CLIError(f"cannot listen on {host}:{port}: {exc.strerror or exc}") from None
    sock.listen(64)
    return sock


def cmd_studio(args: argparse.Namespace) -> int:
    try:
        import uvicorn

        from pfcdob.studio.app import create_app
    except ImportError as exc:
        raise CLIError(f"pfcdob studio needs its extra ({exc.name} is missing): "
                       "pip install 'pfcdob[studio]'") from None
    local = args.host in LOCAL_HOSTS
    token = args.token
    if token is not None and (not token or not token.isprintable() or " " in token):
        raise CLIError("--token must be a non-empty printable string without spaces")
    if token is None and not local:
        token = secrets.token_urlsafe(18)
    studio = _studio(args)
    sock = _listen(args.host, args.port)
    studio.warm_up()
    port = sock.getsockname()[1]
    shown = f"[{args.host}]" if ":" in args.host else args.host
    hosts = {f"{h}:{port}" for h in ("127.0.0.1", "localhost", "[::1]")} if local else set()
    from pfcdob.studio.live import Live

    live = Live()
    app = create_app(studio, token=token, hosts=hosts, live=live)
    url = f"http://{shown}:{port}/" + (f"?token={token}" if token else "")
    closing = app.app.state.closing

    class Server(uvicorn.Server):
        def handle_exit(self, sig: int, frame: Any) -> None:
            # the event streams end first (within one poll), so the graceful shutdown
            # has no open response to wait for, cancel and report
            closing.set()
            super().handle_exit(sig, frame)

    # a stream that still hangs is cut after 2 s (uvicorn would wait for it)
    config = uvicorn.Config(app, log_level="warning", access_log=False, lifespan="on",
                            timeout_graceful_shutdown=2)
    server = Server(config)
    print(f"studio: {url}", flush=True)
    m = studio.model
    print(f"model: K={m.gain:.4g} N/MPa, T={m.time_constant:.4g} s, L={m.delay:.4g} s "
          f"({studio.source}); Ctrl-C stops", flush=True)
    if args.open:
        import webbrowser

        webbrowser.open(url)
    try:
        server.run(sockets=[sock])
    finally:
        sock.close()
        live.close()  # also when a second Ctrl-C skipped the app's own shutdown
    return 0
