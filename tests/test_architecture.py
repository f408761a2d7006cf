"""The house rules, checked: layers, imports, public names, signatures and docs."""

from __future__ import annotations

import ast
import importlib
import inspect
import pkgutil
import re
from pathlib import Path

import pytest

import pfcdob

SRC = Path(pfcdob.__file__).parent
REPO = SRC.parent.parent

#: the public names of ``import pfcdob`` (adding one is a decision: add it here too)
PUBLIC = {
    "FOPDT", "PFC", "PFCDOB", "BalloonFinger", "ClosedLoopResult", "DiscreteModel",
    "DisturbanceObserver", "FingerParams", "FitResult", "LTIPlant", "PFCGains",
    "PIDController", "Pacer", "RunConfig", "RunResult", "Sinusoid", "Step", "StepTestData",
    "default_coincidence_points", "discretize", "dob_robustness", "fit_fopdt",
    "identify_fopdt", "metrics", "q_filter", "run_realtime", "simc_pi", "simulate",
    "step_test",
}
PUBLIC_ADDED = {"Controller", "Plant", "PAPER_CUTOFF_HZ", "TuneResult", "tune", "ModelMap",
                "identify_staircase", "staircase_test", "InputLinearized",
                "Hand", "SupplyParams", "ControllerBank"}


def _modules() -> list[str]:
    names = ["pfcdob"]
    for m in pkgutil.walk_packages([str(SRC)], prefix="pfcdob."):
        names.append(m.name)
    return sorted(names)


def _module_path(name: str) -> Path:
    rel = name.split(".")[1:]
    p = SRC.joinpath(*rel)
    return p / "__init__.py" if p.is_dir() else p.with_suffix(".py")


def _imports(name: str, modules: set[str]) -> set[str]:
    """Every pfcdob module ``name`` imports (at module level or inside functions)."""
    tree = ast.parse(_module_path(name).read_text())
    pkg = name if _module_path(name).name == "__init__.py" else name.rpartition(".")[0]
    out: set[str] = set()
    # imports under ``if TYPE_CHECKING:`` are for type checkers only: never executed
    typing_only = {id(n) for blk in ast.walk(tree) if isinstance(blk, ast.If)
                   and getattr(blk.test, "id", None) == "TYPE_CHECKING"
                   for stmt in blk.body for n in ast.walk(stmt)}
    for node in ast.walk(tree):
        if id(node) in typing_only:
            continue
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = pkg.split(".")
                base = ".".join(parts[: len(parts) - node.level + 1] + ([base] if base else []))
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base
                       for a in node.names]
        else:
            continue
        out.update(t for t in targets if t in modules)
    return out


def test_no_import_cycles_between_modules():
    """Package ``__init__`` files are facades (they re-export); every other import edge,
    lazy ones included, must form no cycle."""
    modules = set(_modules())
    facades = {m for m in modules if _module_path(m).name == "__init__.py"}
    graph = {m: _imports(m, modules) - facades for m in modules - facades}
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for n in sorted(graph.get(m, ())):
            if state.get(n) == 1:
                cycle = [*stack[stack.index(n):], n]
                pytest.fail("import cycle: " + " -> ".join(cycle))
            if n not in state:
                visit(n)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m)


def test_the_core_does_not_import_the_applications():
    modules = set(_modules())
    apps = ("pfcdob.hw", "pfcdob.paper", "pfcdob.cli", "pfcdob.studio")
    for m in modules:
        if m == "pfcdob" or m.startswith(apps):
            continue
        bad = sorted(i for i in _imports(m, modules) if i.startswith(apps))
        assert not bad, f"{m} (core) imports the application layer: {bad}"


def test_no_long_functions_in_the_application_layers():
    """Application code reads as steps: no function over 80 lines in hw/, paper/, cli/,
    studio/."""
    long = []
    for sub in ("hw", "paper", "cli", "studio"):
        for path in sorted((SRC / sub).glob("*.py")):
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                    n = node.end_lineno - node.lineno + 1
                    if n > 80:
                        long.append(f"{sub}/{path.name}:{node.name} ({n} lines)")
    assert not long, "functions over 80 lines: " + ", ".join(long)


def test_public_names_of_import_pfcdob():
    assert set(pfcdob.__all__) == PUBLIC | PUBLIC_ADDED
    for name in pfcdob.__all__:
        assert getattr(pfcdob, name) is not None


def test_nothing_refers_to_files_outside_the_repository():
    hits = []
    for path in [*SRC.rglob("*.py"), *(REPO / "docs").glob("*.md"), REPO / "README.md"]:
        if "DESIGN.md" in path.read_text():
            hits.append(str(path.relative_to(REPO)))
    assert not hits, f"references to DESIGN.md (not in the repository): {hits}"


def test_pfcdob_objects_satisfy_the_protocols():
    m = pfcdob.FOPDT(30.0, 0.15, 0.02)
    for ctl in (pfcdob.PFC(m), pfcdob.PFCDOB(m), pfcdob.PFCDOB(m, dob=False),
                pfcdob.PIDController.from_fopdt(m)):
        assert isinstance(ctl, pfcdob.Controller), ctl
    from pfcdob.mpc import MPCController

    assert isinstance(MPCController(m), pfcdob.Controller)
    for plant in (pfcdob.BalloonFinger(), pfcdob.LTIPlant(m)):
        assert isinstance(plant, pfcdob.Plant), plant
    from pfcdob.hw.backends import Backend, FaultInjector, VirtualBackend

    vb = VirtualBackend()
    assert isinstance(vb, Backend) and isinstance(FaultInjector(vb, []), Backend)
    assert not isinstance(object(), pfcdob.Controller)


# -- signatures and docs, after python-control's kwargs_test -------------------------------
#: modules whose public callables are checked (the library's public surface)
CHECKED_MODULES = (
    "pfcdob", "pfcdob.models", "pfcdob.pfc", "pfcdob.dob", "pfcdob.pfc_dob",
    "pfcdob.identify", "pfcdob.modelio", "pfcdob.metrics", "pfcdob.robustness",
    "pfcdob.plants", "pfcdob.finger", "pfcdob.loop", "pfcdob.batch", "pfcdob.sweep",
    "pfcdob.baselines", "pfcdob.mpc", "pfcdob.hw.runner", "pfcdob.hw.backends",
    "pfcdob.hw.faults", "pfcdob.hw.pacing", "pfcdob.hw.runlog", "pfcdob.hw.steptest",
    "pfcdob.paper.experiments",
)
#: ``**kwargs`` that are documented pass-throughs: line styles to matplotlib, parameter
#: overrides checked against FingerParams' fields (unknown ones raise TypeError)
VAR_KEYWORD_OK = {"ClosedLoopResult.plot", "BalloonFinger"}


def _public_callables():
    seen = set()
    for modname in CHECKED_MODULES:
        mod = importlib.import_module(modname)
        for name in getattr(mod, "__all__", []):
            obj = getattr(mod, name)
            if not callable(obj) or id(obj) in seen or not getattr(
                    obj, "__module__", "").startswith("pfcdob"):
                continue
            seen.add(id(obj))
            if inspect.isclass(obj):
                if getattr(obj, "_is_protocol", False):
                    continue  # a Protocol has no constructor of its own
                if obj.__init__ is not object.__init__ and "__init__" in vars(obj):
                    yield f"{name}", obj.__init__, obj.__doc__
                for meth_name, meth in vars(obj).items():
                    if meth_name.startswith("_") or not inspect.isfunction(meth):
                        continue
                    yield f"{name}.{meth_name}", meth, meth.__doc__
            elif inspect.isfunction(obj):
                yield name, obj, obj.__doc__


def _documented(doc: str | None) -> set[str] | None:
    """Parameter names of a numpydoc ``Parameters`` section (None: there is none)."""
    if not doc:
        return None
    doc = inspect.cleandoc(doc)
    m = re.search(r"^Parameters\n-+\n(.*?)(?:\n\S[^\n]*\n-+\n|\Z)", doc, re.S | re.M)
    if not m:
        return None
    names: set[str] = set()
    for line in m.group(1).splitlines():
        if line and not line[0].isspace():
            head = line.split(" : ")[0]
            names.update(n.strip().lstrip("*") for n in head.split(","))
    return names


CALLABLES = list(_public_callables())


@pytest.mark.parametrize("name,func,doc", CALLABLES, ids=[c[0] for c in CALLABLES])
def test_public_callables_reject_unknown_keywords_and_document_their_parameters(
        name, func, doc):
    params = [p for p in inspect.signature(func).parameters.values()
              if p.name not in ("self", "cls")]
    if name not in VAR_KEYWORD_OK:
        assert all(p.kind is not p.VAR_KEYWORD for p in params), \
            f"{name} accepts **kwargs: let the signature speak"
    if not params:
        return
    documented = _documented(doc)
    assert documented is not None, f"{name} takes {[p.name for p in params]} but its " \
        "docstring has no numpydoc Parameters section"
    missing = [p.name for p in params if p.name not in documented]
    assert not missing, f"{name}: parameters not documented: {missing}"


def test_every_python_path_the_docs_cite_exists():
    """A path like `pfcdob/x.py`, `src/pfcdob/x.py` or `tools/x.py` named in README.md or
    docs/ must exist (a stale one misleads the reader)."""
    import re as _re

    repo = Path(__file__).resolve().parents[1]
    missing = []
    for doc in [repo / "README.md", *(repo / "docs").glob("*.md"),
                repo / "tools" / "studies" / "README.md"]:
        for m in _re.findall(r"`((?:src/)?(?:pfcdob|tools)/[\w/]+\.py)`", doc.read_text()):
            cands = [repo / m, repo / "src" / m]
            if not any(c.exists() for c in cands):
                missing.append(f"{doc.name}: {m}")
    assert not missing, missing
