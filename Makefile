# Set-up and entry points. `make test` and `make demo` do all of the set-up on a fresh machine:
# Debian packages (EGL/Mesa for headless rendering, Node.js for the independent glTF checkers, Chromium for the
# viewer page's browser tests), a virtual environment with the pinned Python dependencies, the pinned npm packages,
# and three.js copied from them into the package for the viewer page.

PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
DEBIAN_PACKAGES := libegl1 libegl-mesa0 libgl1-mesa-dri chromium
THREE_ASSET := blarm_jax/assets/viewer/three.modules.json.gz
CONFIG ?= experiments/configs/demo.py
WORKDIR ?= workdirs/$(notdir $(basename $(CONFIG)))
SUDO := $(shell [ "$$(id -u)" = 0 ] || echo sudo)

.PHONY: setup system-deps test demo train bench clean

setup: system-deps $(STAMP) node_modules/.installed $(THREE_ASSET)

system-deps:
	@missing=""; for p in $(DEBIAN_PACKAGES); do \
	  dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	command -v node >/dev/null 2>&1 && command -v npm >/dev/null 2>&1 || missing="$$missing nodejs npm"; \
	if [ -n "$$missing" ]; then \
	  echo "installing Debian packages:$$missing"; \
	  $(SUDO) apt-get update -qq && $(SUDO) env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing; \
	fi

$(STAMP): pyproject.toml requirements.lock
	@[ -x $(PY) ] || $(PYTHON) -m venv $(VENV) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip==26.3 || true
	$(PY) -m pip install -q -r requirements.lock
	$(PY) -m pip install -q --no-deps -e .
	@touch $@

node_modules/.installed: package.json package-lock.json
	npm ci --no-audit --no-fund --silent
	@touch $@

$(THREE_ASSET): $(STAMP) node_modules/.installed blarm_jax/io/viewer.py
	$(PY) -m blarm_jax.io.viewer node_modules/three --out $@

# Two workers, each test file on one of them (its module fixtures built once): 11.0 min on 2 cores against 15.4 min
# in one process, 13.3 min with the files split between the workers (--dist worksteal: module fixtures built
# twice). TEST_WORKERS=0 runs the suite in one process.
TEST_WORKERS ?= 2
test: setup
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile tests

demo: setup
	$(PY) -m blarm_jax.demo

train: setup
	$(PY) -m blarm_jax.train --config $(CONFIG) --workdir $(WORKDIR)

clean:
	rm -rf $(VENV) node_modules out $(THREE_ASSET)
