import os

# one BLAS thread per test process: the suite runs one process per core (pytest-xdist), and
# pfcdob's matrices are small; a BLAS pool per process would only spin (docs/performance.md)
for _v in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import signal  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402

import matplotlib  # noqa: E402
import pytest  # noqa: E402

matplotlib.use("Agg")


#: CPU-bound processes the load fixture starts: as many as the machine's cores, the
#: "two CPU-bound processes beside it" of a busy 2-core lab PC
LOAD_PROCESSES = 2


def _start_load(n: int) -> list[subprocess.Popen]:
    return [subprocess.Popen([sys.executable, "-c", "while True: pass"],
                             stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL)
            for _ in range(n)]


def _stop_load(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        p.kill()
    for p in procs:
        p.wait()


@pytest.fixture
def cpu_load():
    """``LOAD_PROCESSES`` CPU-bound processes beside the test, stopped after it."""
    procs = _start_load(LOAD_PROCESSES)
    try:
        yield procs
    finally:
        _stop_load(procs)


@pytest.fixture(params=["idle", "loaded"])
def machine_load(request):
    """The test twice: as the machine is, and with :func:`cpu_load` beside it (real-time,
    signal and timing-adjacent tests assert what holds on a busy PC too)."""
    if request.param == "idle":
        yield []
        return
    procs = _start_load(LOAD_PROCESSES)
    try:
        yield procs
    finally:
        _stop_load(procs)


@pytest.fixture(autouse=True)
def _sigint_restored(request):
    """Each test leaves SIGINT as it found it. A test that leaves it ignored would hand an
    ignored SIGINT to every process later tests start (kept across exec): their Ctrl-C
    tests would then lose the signal. Restored here, and reported as a warning naming the
    test, so that the leak is found and fixed where it is."""
    import signal
    import threading
    import warnings

    if threading.current_thread() is not threading.main_thread():  # pragma: no cover
        yield
        return
    before = signal.getsignal(signal.SIGINT)
    yield
    after = signal.getsignal(signal.SIGINT)
    if after is not before:
        signal.signal(signal.SIGINT, before)
        warnings.warn(f"{request.node.nodeid} left SIGINT as {after!r} (restored)",
                      stacklevel=1)


def pytest_collection_modifyitems(config, items):
    """The tests marked slow first (stable order otherwise): run in parallel, the longest
    start at once instead of leaving one worker busy at the end while the others idle."""
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)


def _cli_argv(*args: str) -> list[str]:
    """``pfcdob ARGS`` as a subprocess command line (this interpreter)."""
    return [sys.executable, "-c", "import sys; from pfcdob.cli import main; "
            "sys.exit(main(sys.argv[1:]))", *args]


@pytest.fixture
def serve_plant(request):
    """``pfcdob serve-plant --port 0`` in a subprocess; yields ``(proc, port)``.

    Lock-step by default (``--free-run-after 60``): the served finger steps once per
    command, so what a client measures is the finger's whatever the machine's load (a
    late client on a busy machine would otherwise let it step on its own). Other options:
    the parameter, when the test is parametrized indirectly."""
    extra = list(getattr(request, "param", ["--free-run-after", "60"]))
    proc = subprocess.Popen(_cli_argv("serve-plant", "--port", "0", *extra),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        line = proc.stdout.readline()
        assert "listening on udp://127.0.0.1:" in line, line
        yield proc, int(line.split("udp://127.0.0.1:")[1].split()[0])
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        proc.stdout.close()


@pytest.fixture
def bank_designs():
    """A factory of five controllers of every kind a bank takes, at 2 ms: PFC+DOB, PFC
    alone, scheduled over a two-point map on the setpoint and on the measurement, and
    another model with its own cutoff and a rate limit (each call gives new objects)."""
    import pfcdob
    from pfcdob.models import ModelMap

    def make():
        m = pfcdob.FOPDT(52.8, 0.385, 0.068)
        mm = ModelMap([1.0, 3.0], [m, pfcdob.FOPDT(45.0, 0.3, 0.068)])
        return [pfcdob.PFCDOB(m, 0.002, 0.1, u_min=-0.4, u_max=0.18),
                pfcdob.PFCDOB(m, 0.002, 0.05, dob=False, u_min=-0.4, u_max=0.18),
                pfcdob.PFCDOB(mm, 0.002, 0.1, u_min=-0.4, u_max=0.18),
                pfcdob.PFCDOB(mm, 0.002, 0.08, u_min=-0.4, u_max=0.18, schedule="measurement"),
                pfcdob.PFCDOB(pfcdob.FOPDT(30.0, 0.2, 0.01), 0.002, 0.08, cutoff_hz=5.0,
                              rate_limit=2.0)]
    return make
