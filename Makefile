# Two commands on a fresh machine: `make demo` and `make test` (see README).
PYTHON ?= python3.11
VENV := .venv
VENV5 := .venv-blender5
VENV42 := .venv-blender42
PY := $(VENV)/bin/python
PY5 := $(VENV5)/bin/python
PY42 := $(VENV42)/bin/python
# The ZeroEGGS character, when ../shared is beside the checkout (the demo falls back to our own rig).
CHARACTER ?= $(wildcard ../shared/zeggs/LaForgeFemale.fbx)
# CPU wheel that lies on this machine's disk; elsewhere any torch>=2.2 works.
TORCH_PIN ?= torch==2.13.0

.PHONY: demo test test-fast lint system-deps venv venv5 venv42 bench clean

system-deps:
	@command -v espeak-ng >/dev/null && command -v sox >/dev/null || \
	  (apt-get update -qq && apt-get install -y -qq espeak-ng sox libsndfile1 >/dev/null)

$(VENV)/.stamp: pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q "$(TORCH_PIN)" "numpy==1.26.4"
	$(PY) -m pip install -q -e ".[dev,blender]"
	touch $@

$(VENV5)/.stamp: pyproject.toml
	test -x $(PY5) || $(PYTHON) -m venv $(VENV5)
	$(PY5) -m pip install -q "$(TORCH_PIN)" "numpy==1.26.4" "bpy==5.0.1"
	$(PY5) -m pip install -q -e ".[dev]"
	touch $@

# Blender 4.2 LTS. Its PyPI module has no Audaspace: tests that need a sound strip skip there, saying why.
$(VENV42)/.stamp: pyproject.toml
	test -x $(PY42) || $(PYTHON) -m venv $(VENV42)
	$(PY42) -m pip install -q "$(TORCH_PIN)" "numpy==1.26.4" "bpy==4.2.23"
	$(PY42) -m pip install -q -e ".[dev]"
	touch $@

venv: $(VENV)/.stamp
venv5: $(VENV5)/.stamp
venv42: $(VENV42)/.stamp

demo: system-deps venv
	mkdir -p out
	$(VENV)/bin/gesture generate --audio examples/speech.wav --style examples/style_oration.bvh --out out/demo.bvh --seed 0
	$(PY) -m blender_addon.batch --audio examples/speech.wav --style examples/style_oration.bvh --seed 0 \
	  $(if $(CHARACTER),--character $(CHARACTER)) --out out/demo.blend --preview out/demo.png
	@echo "demo: out/demo.bvh, out/demo.blend and its preview out/demo.png"

test: system-deps venv venv5 venv42
	$(VENV)/bin/ruff check .
	$(PY) -m pytest -q
	$(PY5) -m pytest -q -m blender
	$(PY42) -m pytest -q -m blender

test-fast: system-deps venv
	$(PY) -m pytest -q -m "not slow"

lint: venv
	$(VENV)/bin/ruff check .

bench: venv
	for f in bench/*.py; do $(PY) $$f || exit 1; done

clean:
	rm -rf $(VENV) $(VENV5) $(VENV42) dist out .pytest_cache
