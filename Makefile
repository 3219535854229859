# Quick start: `make demo` runs the whole job on the embedded default town; `make test` runs the tests.
# Both create .venv and install what they need (idempotent).

PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
DEMO_OUT ?= out/demo
# System libraries: libusb for Open3D, EGL + Mesa (llvmpipe) for the headless GL renderer.
APT_LIBS := libusb-1.0-0 libegl1 libegl-mesa0 libgl1-mesa-dri libgomp1

.PHONY: all install sysdeps demo test bench clean

all: install

sysdeps:
	@missing=""; for p in $(APT_LIBS); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  echo "installing system packages:$$missing"; \
	  SUDO=""; [ "$$(id -u)" = 0 ] || SUDO=sudo; \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq $$missing; \
	fi

$(STAMP): pyproject.toml
	$(MAKE) sysdeps
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[test]'
	touch $(STAMP)

install: $(STAMP)

demo: install
	$(VENV)/bin/slamsteer demo --out $(DEMO_OUT)

test: install
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(PY) -m pytest tests

# Benchmarks print their figures (and the ratio to a peer measured in the same run where one exists).
BENCHES := bench_render bench_record bench_vo bench_map bench_reloc bench_labels
bench: install
	@for b in $(BENCHES); do echo "== python -m eval.$$b"; $(PY) -m eval.$$b || exit 1; done

clean:
	rm -rf $(VENV) out
