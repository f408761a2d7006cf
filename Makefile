# Two commands do all the set-up on a fresh machine:
#   make demo   create .venv, install pfcdob, run `pfcdob reproduce` (the main job)
#   make test   create .venv, install pfcdob with test extras, run the test suite
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
OUT    ?= pfcdob-report

.PHONY: demo test test-quick lint bench clean venv studio screenshots

# The packages are installed by uv (a fast installer: about 15 s here against pip's
# 70 s) when it can be had, else by pip; INSTALLER=pip forces pip (uv reads no
# pip.conf: a lab whose packages come from a mirror set there wants pip).
# The modules are compiled to bytecode at install, as pip does by default (uv only when
# asked: --compile-bytecode) and for the editable install's own modules (compileall):
# where PYTHONDONTWRITEBYTECODE is set, nothing is compiled later, and every process
# (the suite starts about a hundred) would compile numpy to matplotlib from source,
# 1.4-3.2 s of CPU each, measured (docs/performance.md).
INSTALLER ?= uv

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	if [ "$(INSTALLER)" = uv ]; then $(BIN)/python -m pip install --quiet uv || true; \
	else $(BIN)/python -m pip install --quiet --upgrade pip; fi

$(VENV)/.installed: $(BIN)/python pyproject.toml
	if [ "$(INSTALLER)" = uv ] && $(BIN)/python -m uv --version >/dev/null 2>&1; then \
	    $(BIN)/python -m uv pip install --quiet --compile-bytecode --python $(BIN)/python \
	        -e '.[test]' || $(BIN)/python -m pip install --quiet -e '.[test]'; \
	else $(BIN)/python -m pip install --quiet -e '.[test]'; fi
	$(BIN)/python -m compileall -q -j 0 src  # the editable install's own modules
	$(BIN)/python -m pfcdob._warmup  # compile the numba kernels now, not in the first run
	touch $@

venv: $(VENV)/.installed

demo: $(VENV)/.installed
	MPLBACKEND=Agg $(BIN)/pfcdob reproduce --out $(OUT) --overwrite

# the whole suite, in parallel on every core (pytest-xdist)
test: $(VENV)/.installed
	MPLBACKEND=Agg $(BIN)/python -m pytest -q -n auto
	$(BIN)/ruff check src tests benchmarks examples tools

# for development: the suite less the tests marked slow
test-quick: $(VENV)/.installed
	MPLBACKEND=Agg $(BIN)/python -m pytest -q -n auto -m "not slow"

studio: $(VENV)/.installed
	$(BIN)/pfcdob studio --open

# the studio's screenshots and latency figure in docs/img, made by its browser test
screenshots: $(VENV)/.installed
	PFCDOB_SCREENSHOTS=docs/img $(BIN)/python -m pytest -q tests/test_studio_browser.py

lint: $(VENV)/.installed
	$(BIN)/ruff check src tests benchmarks examples tools

bench: $(VENV)/.installed
	$(BIN)/python benchmarks/bench_step.py
	$(BIN)/python benchmarks/bench_mpc.py
	$(BIN)/python benchmarks/bench_batch.py
	$(BIN)/python benchmarks/bench_c.py

clean:
	rm -rf $(VENV) $(OUT) build *.egg-info src/*.egg-info
