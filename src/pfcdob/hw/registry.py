"""Plant URLs: which backend class a ``--plant`` names, and opening it.

A plant URL is ``SCHEME:ADDRESS?key=value&...`` (the query optional)::

    virtual                                   the in-process virtual finger
    udp://127.0.0.1:47900                     pfcdob's UDP protocol (docs/hardware.md)
    serial:/dev/ttyACM0?baudrate=230400       pfcdob's serial line protocol
    python:mylab.daq:ForceRig?device=Dev1     a class of an importable module
    mydaq:Dev1?rate=1000                      a scheme an installed package registers

The scheme names a backend class registered under the entry-point group
``pfcdob.backends`` (scheme name -> ``module:Class``), as python-can registers its
interfaces under ``can.interface``; pfcdob's own ``virtual``, ``udp`` and ``serial``
are registered the same way in its pyproject. ``python:MODULE:CLASS`` loads a class
without registering it.

Construction: a class that defines a ``from_url(address, **options)`` classmethod
itself (not inherited) is built by it; any other class as
``Class(address, **options)`` (``Class(**options)`` when the address is empty).
``options`` are the query's ``key=value`` pairs, each value read as an int, a
float, ``true``/``false`` or else a string, plus those of the command line (``ts``,
and ``seed``, ``baudrate``, ``reset`` where the command has them) that the class's
signature accepts; the query wins over the command line. The object built must have
the backend protocol's ``read``, ``write`` and ``close`` (docs/hardware.md, "Adding
a backend").

Every failure (no such scheme, a module that does not import, a class that is not
there, options it does not take, a device it cannot open) is a :class:`PlantURLError`
of one line naming the URL.
"""

from __future__ import annotations

import importlib
import inspect
import math
from collections.abc import Iterable, Mapping
from importlib import metadata
from typing import Any
from urllib.parse import parse_qsl

__all__ = ["ENTRY_POINT_GROUP", "PlantURLError", "context_taken", "load_backend_class",
           "open_plant", "parse_plant_url", "schemes"]

#: the entry-point group of backend classes (scheme name -> class)
ENTRY_POINT_GROUP = "pfcdob.backends"

#: the methods a backend must have (``describe``, ``sync``, ``confirm_safe`` optional)
REQUIRED_METHODS = ("read", "write", "close")


class PlantURLError(ValueError):
    """A plant URL that names no backend, or one that cannot be opened (one line)."""


def schemes() -> dict[str, metadata.EntryPoint]:
    """The registered schemes: entry points of :data:`ENTRY_POINT_GROUP` by name."""
    return {ep.name: ep for ep in metadata.entry_points(group=ENTRY_POINT_GROUP)}


def _value(text: str) -> Any:
    low = text.lower()
    if low in ("true", "false"):
        return low == "true"
    for kind in (int, float):
        try:
            v = kind(text)
        except ValueError:
            continue
        if kind is float and not math.isfinite(v):
            break
        return v
    return text


def parse_plant_url(url: str) -> tuple[str, str, dict[str, Any]]:
    """``(scheme, address, options)`` of a plant URL.

    ``python:MODULE:CLASS?...`` has the address ``MODULE:CLASS``; ``udp://H:P`` the
    address ``//H:P``; ``virtual`` the scheme ``virtual`` and an empty address.

    Raises
    ------
    PlantURLError
        For an empty URL, an empty scheme, a malformed query or a repeated key.
    """
    if not isinstance(url, str) or not url.strip():
        raise PlantURLError(f"plant URL {url!r}: empty")
    head, sep, query = url.partition("?")
    scheme, _, address = head.partition(":")
    if not scheme or not scheme.replace("-", "").replace("_", "").replace(".", "").isalnum():
        raise PlantURLError(f"plant URL {url!r}: expected SCHEME:ADDRESS (e.g. udp://HOST:PORT)")
    options: dict[str, Any] = {}
    if sep:
        try:
            pairs = parse_qsl(query, keep_blank_values=True, strict_parsing=True)
        except ValueError:
            raise PlantURLError(f"plant URL {url!r}: the options after '?' must be "
                                "key=value pairs joined by '&'") from None
        for k, v in pairs:
            if not k.isidentifier():
                raise PlantURLError(f"plant URL {url!r}: option name {k!r} is not a "
                                    "Python identifier")
            if k in options:
                raise PlantURLError(f"plant URL {url!r}: option {k!r} given twice")
            options[k] = _value(v)
    return scheme, address, options


def load_backend_class(scheme: str, address: str, url: str = "") -> tuple[type, str]:
    """The class a scheme names, and the address left for it.

    ``python`` imports ``MODULE:CLASS`` from the address (the address left is empty);
    any other scheme is looked up among the registered entry points.
    """
    url = url or f"{scheme}:{address}"
    if scheme == "python":
        module, sep, name = address.rpartition(":")
        if not sep or not module or not name:
            raise PlantURLError(f"plant URL {url!r}: expected python:MODULE:CLASS")
        try:
            mod = importlib.import_module(module)
        except Exception as exc:  # an import error of the user's module, in one line
            raise PlantURLError(f"plant URL {url!r}: cannot import {module!r}: "
                                f"{type(exc).__name__}: {exc}") from None
        cls = getattr(mod, name, None)
        if cls is None:
            raise PlantURLError(f"plant URL {url!r}: module {module!r} has no {name!r}")
        return cls, ""
    known = schemes()
    ep = known.get(scheme)
    if ep is None:
        names = ", ".join(sorted({*known, "python"}))
        raise PlantURLError(f"plant URL {url!r}: no backend registered for {scheme!r} "
                            f"(known: {names}; or python:MODULE:CLASS)")
    try:
        cls = ep.load()
    except Exception as exc:
        raise PlantURLError(f"plant URL {url!r}: the backend {ep.value!r} registered for "
                            f"{scheme!r} does not load: {type(exc).__name__}: {exc}") from None
    return cls, address


def _accepted(fn: Any, context: Mapping[str, Any]) -> dict[str, Any]:
    """The items of ``context`` that ``fn``'s signature takes by keyword."""
    try:
        params = inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return {}
    if any(p.kind is p.VAR_KEYWORD for p in params.values()):
        return dict(context)
    return {k: v for k, v in context.items()
            if k in params and params[k].kind in (params[k].POSITIONAL_OR_KEYWORD,
                                                  params[k].KEYWORD_ONLY)}


def _builder(url: str) -> tuple[Any, str, dict[str, Any], Any, Any]:
    """``(class, address, options, from_url or None, what builds it)`` of a plant URL."""
    scheme, address, options = parse_plant_url(url)
    cls, address = load_backend_class(scheme, address, url)
    # a from_url of the class itself (not inherited: a subclass with its own constructor
    # is built by that constructor)
    factory = cls.__dict__.get("from_url") if isinstance(cls, type) else None
    factory = cls.from_url if factory is not None else None
    build = factory if factory is not None else cls
    if not callable(build):
        raise PlantURLError(f"plant URL {url!r}: {cls!r} is not a class")
    return cls, address, options, factory, build


def context_taken(url: str, keys: Iterable[str]) -> set[str]:
    """Which of the context ``keys`` (``seed``, ``baudrate``, ``reset``) the URL's backend
    takes (:func:`open_plant` passes it only those, or an option of the URL sets them):
    a command option behind a key it does not take has no effect.

    Raises
    ------
    PlantURLError
        As :func:`open_plant`, for a URL whose backend cannot be found.
    """
    _, _, options, _, build = _builder(url)
    return set(_accepted(build, dict.fromkeys(keys))) - set(options)


def open_plant(url: str, **context: Any) -> Any:
    """Open the backend a plant URL names (module docstring).

    Parameters
    ----------
    url : str
        The plant URL.
    **context
        What the command knows (``ts``, ``seed``, ``baudrate``, ``reset``): passed to
        the class where its signature takes them, under the query's options.

    Returns
    -------
    Backend

    Raises
    ------
    PlantURLError
        One line naming the URL, for every failure to find, build or open it.
    """
    from pfcdob.hw.backends import BackendError

    cls, address, options, factory, build = _builder(url)
    if "ts" in options and "ts" in context and options["ts"] != context["ts"]:
        raise PlantURLError(f"plant URL {url!r}: the sample time is the command's --ts "
                            f"({context['ts']:g} s), not an option of the URL")
    kwargs = {**_accepted(build, context), **options}
    name = getattr(cls, "__qualname__", repr(cls))
    try:
        if factory is not None:
            backend = factory(address, **kwargs)
        else:
            backend = cls(address, **kwargs) if address else cls(**kwargs)
    except TypeError as exc:  # options the class does not take
        raise PlantURLError(f"plant URL {url!r}: {name}: {exc}") from None
    except (BackendError, OSError, ValueError) as exc:
        raise PlantURLError(f"plant URL {url!r}: {exc}") from None
    except Exception as exc:  # a user's class failing its own way: one line, not a trace
        raise PlantURLError(f"plant URL {url!r}: {name}: {type(exc).__name__}: {exc}"
                            ) from None
    missing = [m for m in REQUIRED_METHODS if not callable(getattr(backend, m, None))]
    if missing:
        raise PlantURLError(f"plant URL {url!r}: {name} is not a backend: it has no "
                            f"{', '.join(missing)} (docs/hardware.md, 'Adding a backend')")
    return backend
