# make demo: set up and run the main job.  make test: set up and pass the whole suite.
# make test-fast: the suite without the tests marked slow.
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test test-fast setup bench clean rt-tools view-tools

# setuptools prints an informational notice on every editable install of a flat layout
# ("Editable installation. Please be careful with folders ..."): silenced by its text only.
$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	PYTHONWARNINGS='ignore:Editable installation' $(BIN)/pip install -q -e '.[test]'
	touch $(STAMP)

setup: $(STAMP) rt-tools

# apt_want PKG:COMMAND...,WHAT: install each Debian package whose command is missing when this runs
# as root with apt (apt-get update first only if the install fails); otherwise say so. Never fails:
# the tools that need them say it again.
define apt_want
	@missing=""; for pc in $(1); do command -v $${pc#*:} >/dev/null 2>&1 || missing="$$missing $${pc%%:*}"; done; \
	if [ -n "$$missing" ]; then \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
	    { DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing >/dev/null 2>&1 || \
	      { apt-get update -qq >/dev/null 2>&1 && \
	        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing >/dev/null 2>&1; }; } \
	    && echo "make: installed$$missing ($(2))" \
	    || echo "make: could not install$$missing with apt-get; $(2) run without them"; \
	  else echo "make: missing$$missing (apt-get install$$missing, as root) for $(2)"; fi; \
	fi
endef

# hil jitter / hil soak: cyclictest (Debian's rt-tests) for the OS floor, stress-ng for --load
# (without them hil jitter leaves cyclictest out and --load uses its built-in generator).
rt-tools:
	$(call apt_want,rt-tests:cyclictest stress-ng:stress-ng,hil jitter)

# the live-view tests take pictures of the Rerun web viewer in headless Chromium (logs.browser).
view-tools:
	$(call apt_want,chromium:chromium,the live-view tests)

demo: $(STAMP)
	$(BIN)/hil demo

test: $(STAMP) rt-tools view-tools
	$(BIN)/python -m pytest -q

test-fast: $(STAMP)
	$(BIN)/python -m pytest -q -m "not slow" -n auto

bench: $(STAMP)
	rc=0; for b in bench/bench_*.py; do $(BIN)/python $$b || { echo "$$b: exit $$?"; rc=1; }; done; exit $$rc

clean:
	rm -rf $(VENV) runs .pytest_cache
