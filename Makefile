# bfly: the two commands. `make demo` and `make test` do all set-up on a fresh machine.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test venv clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip

$(STAMP): $(BIN)/python pyproject.toml
	$(BIN)/python -m pip install -q -e '.[test]'
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(BIN)/bfly demo

# The simulated-clock tests on two workers, then the wall-clock ones (marked `realtime` in
# tests/conftest.py) one at a time; both halves always run, the target fails if either did.
# The sources are byte-compiled first (~0.6 s): where PYTHONDONTWRITEBYTECODE is set, every
# `bfly` process the tests start would otherwise compile each module it imports (~0.15 s each).
# The dynamics kernels (numba) are compiled into their cache next (~3 s on a clean checkout, ~0.6 s
# when cached): once, not in each worker and `bfly` process that steps a plant.
PYTEST := $(BIN)/python -m pytest -q -p no:cacheprovider
test: $(STAMP)
	@$(BIN)/python -m compileall -q -j 0 gains firmware_py hal vision sim_hal tools >/dev/null
	@$(BIN)/python -c "from gains.models import butterfly_kernels as k; k.warm(every=True)"
	@$(PYTEST) -m "not realtime" -n 2 --dist loadfile tests; a=$$?; \
	$(PYTEST) -m realtime tests; b=$$?; \
	echo "make test: simulated-clock half exit $$a, real-time half exit $$b"; \
	test $$a -eq 0 -a $$b -eq 0

clean:
	rm -rf $(VENV) build *.egg-info
