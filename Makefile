# make demo: set up and run the main job.  make test: set up and pass the whole suite.
# make test-fast: the suite without the tests marked slow.
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test test-fast setup bench clean rt-tools

# setuptools prints an informational notice on every editable install of a flat layout
# ("Editable installation. Please be careful with folders ..."): silenced by its text only.
$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	PYTHONWARNINGS='ignore:Editable installation' $(BIN)/pip install -q -e '.[test]'
	touch $(STAMP)

setup: $(STAMP) rt-tools

# hil jitter / hil soak: cyclictest (Debian's rt-tests) for the OS floor, stress-ng for --load.
# Installed where missing when this runs as root with apt; otherwise it says so and the tools
# say it again (hil jitter leaves cyclictest out, --load uses its built-in generator). Never fails.
rt-tools:
	@missing=""; command -v cyclictest >/dev/null 2>&1 || missing="$$missing rt-tests"; \
	command -v stress-ng >/dev/null 2>&1 || missing="$$missing stress-ng"; \
	if [ -n "$$missing" ]; then \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
	    { DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing >/dev/null 2>&1 || \
	      { apt-get update -qq >/dev/null 2>&1 && \
	        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing >/dev/null 2>&1; }; } \
	    && echo "make: installed$$missing (for hil jitter)" \
	    || echo "make: could not install$$missing with apt-get; hil jitter runs without them"; \
	  else echo "make: missing$$missing (apt-get install$$missing, as root); hil jitter runs without them"; fi; \
	fi

demo: $(STAMP)
	$(BIN)/hil demo

test: $(STAMP) rt-tools
	$(BIN)/python -m pytest -q

test-fast: $(STAMP)
	$(BIN)/python -m pytest -q -m "not slow" -n auto

bench: $(STAMP)
	rc=0; for b in bench/bench_*.py; do $(BIN)/python $$b || { echo "$$b: exit $$?"; rc=1; }; done; exit $$rc

clean:
	rm -rf $(VENV) runs .pytest_cache
