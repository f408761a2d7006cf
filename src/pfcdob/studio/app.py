"""The studio's web app: a Starlette application, its page and assets from the package.

Routes (every one checks the token when one is set; see :func:`create_app`):

- ``GET /``: the page; ``GET /static/...``: its script, styles and uPlot;
- ``GET /api/defaults``: what the page starts from;
- ``POST /api/simulate``: a design's experiments (:meth:`Studio.simulate`);
- ``POST /api/population?n=N``: the population (:meth:`Studio.population`);
- ``POST /api/export/design``, ``POST /api/export/c``: the design file, the C zip;
- ``GET /api/live/status``, ``GET /api/live/stream`` (server-sent events),
  ``POST /api/live/attach``, ``POST /api/live/start``,
  ``POST /api/live/safe-stop``: the Live view (commands refuse a foreign Origin).

Bad input is a 400 with ``{"error": "<one line>"}``, never a traceback.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import json
import math
import threading
from pathlib import Path
from typing import Any

from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.requests import Request
from starlette.responses import (
    FileResponse,
    JSONResponse,
    PlainTextResponse,
    Response,
    StreamingResponse,
)
from starlette.routing import Mount, Route
from starlette.staticfiles import StaticFiles

from pfcdob._priority import background_executor
from pfcdob.studio.compute import Studio, StudioError
from pfcdob.studio.live import Live, LiveError

__all__ = ["STATIC", "create_app"]

#: the page's assets, shipped in the package
STATIC = Path(__file__).parent / "static"
COOKIE = "pfcdob_studio_token"  # + "_PORT": cookies do not tell ports apart
#: the largest request body the API reads (bytes)
MAX_BODY = 1 << 20
#: seconds between event-stream polls (the Live view's frame rate is 1 / this)
STREAM_INTERVAL = 0.02


class _Guard:
    """ASGI middleware: the token (query, header or cookie) and the Host header."""

    def __init__(self, app: Any, token: str | None, hosts: set[str]) -> None:
        self.app, self.token, self.hosts = app, token, hosts

    async def __call__(self, scope: dict[str, Any], receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        req = Request(scope)
        host = req.headers.get("host", "")
        if self.hosts and host not in self.hosts:
            await PlainTextResponse(f"forbidden: unexpected Host {host!r}",
                                    status_code=403)(scope, receive, send)
            return
        if self.token is not None:
            given = (req.query_params.get("token") or req.headers.get("x-studio-token")
                     or req.cookies.get(_cookie(req)) or "")
            if not hmac.compare_digest(given.encode(), self.token.encode()):
                await PlainTextResponse("forbidden: this studio needs its token",
                                        status_code=403)(scope, receive, send)
                return
        await self.app(scope, receive, send)


def _cookie(request: Request) -> str:
    """The token cookie's name for this server's port."""
    port = request.url.port or (443 if request.url.scheme == "https" else 80)
    return f"{COOKIE}_{port}"


def _error(msg: str, status: int = 400) -> JSONResponse:
    return JSONResponse({"error": msg.splitlines()[0] if msg else "error"}, status_code=status)


async def _body(request: Request) -> Any:
    raw = bytearray()
    async for chunk in request.stream():
        raw += chunk
        if len(raw) > MAX_BODY:
            raise StudioError(f"request body too large (at most {MAX_BODY} bytes)")
    try:
        return json.loads(bytes(raw) or b"{}", parse_constant=_no_constant)
    except RecursionError:
        raise StudioError("the request is nested too deeply") from None
    except ValueError as exc:
        raise StudioError(f"the request is not valid JSON: {exc}") from None


def _no_constant(name: str) -> Any:
    raise ValueError(f"{name} is not a number here")


def _same_origin(request: Request) -> bool:
    """A command's Origin, when a browser sends one, must be the page's own."""
    origin = request.headers.get("origin")
    if origin is None:
        return True
    return origin in (f"http://{request.headers.get('host', '')}",
                      f"https://{request.headers.get('host', '')}")


class _Handlers:
    """The endpoints, over one Studio and one Live attachment."""

    def __init__(self, studio: Studio, token: str | None, live: Live) -> None:
        self.studio, self.token, self.live = studio, token, live
        #: set when the server shuts down: the event streams end
        self.closing = threading.Event()
        #: the computations (a design's experiments, its population, its exports) while a
        #: run the studio watches is live: one thread at a lower priority than the run
        #: (pfcdob._priority); otherwise, and for the Live view's commands (Start, Safe
        #: stop), the normal threads
        self.compute = background_executor("studio-compute")

    async def page(self, request: Request) -> Response:
        resp = FileResponse(STATIC / "index.html", headers={"Cache-Control": "no-store"})
        if self.token is not None and request.query_params.get("token") == self.token:
            resp.set_cookie(_cookie(request), self.token, httponly=True, samesite="strict")
        return resp

    async def defaults(self, request: Request) -> Response:
        return JSONResponse(self.studio.defaults())

    async def _api(self, request: Request, fn: Any, background: bool = True) -> Response:
        # every POST comes from the page itself (or a script, which sends no Origin): a
        # foreign page must not make the studio compute, or command, anything
        if not _same_origin(request):
            return _error("forbidden: a request from another origin", 403)
        try:
            body = await _body(request)
            if background and self.live.run_live:
                return await asyncio.get_running_loop().run_in_executor(self.compute, fn,
                                                                         body)
            return await run_in_threadpool(fn, body)
        except (StudioError, LiveError) as exc:
            return _error(str(exc))
        except (ValueError, OverflowError, RecursionError) as exc:  # a check missed: 400
            return _error(f"bad request: {exc}")

    async def _command(self, request: Request, fn: Any) -> Response:
        return await self._api(request, fn, background=False)

    async def simulate(self, request: Request) -> Response:
        return await self._api(request, lambda b: JSONResponse(self.studio.simulate(b)))

    async def population(self, request: Request) -> Response:
        try:
            n = int(request.query_params.get("n", "200"))
        except ValueError:
            return _error("n must be an integer")
        return await self._api(request, lambda b: JSONResponse(self.studio.population(b, n)))

    async def export_design(self, request: Request) -> Response:
        return await self._api(request, lambda b: Response(
            self.studio.design_toml(b), media_type="application/toml",
            headers={"Content-Disposition": 'attachment; filename="design.toml"'}))

    async def export_c(self, request: Request) -> Response:
        return await self._api(request, lambda b: Response(
            self.studio.c_zip(b), media_type="application/zip",
            headers={"Content-Disposition": 'attachment; filename="pfcdob_ctl.zip"'}))

    async def live_status(self, request: Request) -> Response:
        return JSONResponse(self.live.status())

    async def live_attach(self, request: Request) -> Response:
        return await self._command(request, lambda b: JSONResponse(
            {"hello": self.live.attach(_field(b, "path", str))}))

    async def live_start(self, request: Request) -> Response:
        return await self._command(request, self._start)

    def _start(self, b: Any) -> Response:
        if not isinstance(b, dict):
            raise LiveError("the request must be an object")
        extra = set(b) - {"design", "model", "plant", "duration", "reference", "u_min",
                          "u_max"}
        if extra:
            raise LiveError(f"unknown key {sorted(extra)[0]!r}")
        duration = b.get("duration", 20.0)
        if (isinstance(duration, bool) or not isinstance(duration, int | float)
                or not math.isfinite(duration) or not 0 < duration <= 3600):
            raise LiveError(f"duration must be in (0, 3600] s, got {duration!r}")
        reference = b.get("reference", "2.0")
        if not isinstance(reference, str):
            raise LiveError("reference must be a string (as pfcdob run --reference)")
        spec = {"design": b.get("design", {})}
        if "model" in b:
            spec["model"] = b["model"]
        lims = [b.get(k) for k in ("u_min", "u_max")]
        if any(v is not None and (isinstance(v, bool) or not isinstance(v, int | float))
               for v in lims):
            raise LiveError("u_min and u_max must be numbers (MPa)")
        if (lims[0] is None) != (lims[1] is None):
            raise LiveError("give both u_min and u_max (the plant's input limits, MPa)")
        toml = self.studio.design_toml(spec)
        return JSONResponse(self.live.start(toml, b.get("plant", "virtual"), float(duration),
                                            reference,
                                            None if lims[0] is None else tuple(lims)))

    async def live_safe_stop(self, request: Request) -> Response:
        return await self._command(request, lambda b: JSONResponse(
            {"ack": self.live.safe_stop()}))

    async def live_stream(self, request: Request) -> Response:
        try:  # a reconnecting EventSource resumes after the last message it had
            start = int(request.headers.get("last-event-id", "0"))
        except ValueError:
            start = 0

        async def events() -> Any:
            seq = start
            while not (self.closing.is_set() or await request.is_disconnected()):
                seq, msgs = self.live.messages_after(seq)
                if msgs:
                    yield f"id: {seq}\ndata: {json.dumps(msgs, separators=(',', ':'))}\n\n"
                await asyncio.sleep(STREAM_INTERVAL)
        return StreamingResponse(events(), media_type="text/event-stream",
                                 headers={"Cache-Control": "no-store"})


def create_app(studio: Studio, *, token: str | None = None, hosts: set[str] | None = None,
               live: Live | None = None) -> Any:
    """The studio's ASGI application.

    Parameters
    ----------
    studio : Studio
        The computations and defaults.
    token : str, optional
        When given, every request must carry it: ``?token=`` (the page's URL;
        the page then keeps it in a same-site cookie), the ``X-Studio-Token``
        header or that cookie. Without it: 403.
    hosts : set of str, optional
        The Host headers accepted (``127.0.0.1:PORT``...); others get 403 (a
        guard against DNS rebinding). Empty or None: any.
    live : Live, optional
        The Live view's attachment (default: a new one).

    Returns
    -------
    starlette.applications.Starlette wrapped in the token guard
    """
    live = live or Live()
    h = _Handlers(studio, token, live)
    routes = [
        Route("/", h.page),
        Route("/api/defaults", h.defaults),
        Route("/api/simulate", h.simulate, methods=["POST"]),
        Route("/api/population", h.population, methods=["POST"]),
        Route("/api/export/design", h.export_design, methods=["POST"]),
        Route("/api/export/c", h.export_c, methods=["POST"]),
        Route("/api/live/status", h.live_status),
        Route("/api/live/stream", h.live_stream),
        Route("/api/live/attach", h.live_attach, methods=["POST"]),
        Route("/api/live/start", h.live_start, methods=["POST"]),
        Route("/api/live/safe-stop", h.live_safe_stop, methods=["POST"]),
        Mount("/static", StaticFiles(directory=STATIC), name="static"),
    ]

    @contextlib.asynccontextmanager
    async def lifespan(app: Any) -> Any:
        yield
        h.closing.set()
        await run_in_threadpool(live.close)
        h.compute.shutdown(wait=False, cancel_futures=True)

    app = Starlette(routes=routes, lifespan=lifespan)
    app.state.live = live
    app.state.closing = h.closing  # set it to end the event streams (a server's shutdown)
    return _Guard(app, token, set(hosts or ()))


def _field(body: Any, name: str, kind: type) -> Any:
    if not isinstance(body, dict) or not isinstance(body.get(name), kind):
        raise LiveError(f"the request needs {name!r} ({kind.__name__})")
    return body[name]
