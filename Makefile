# Two commands for a newcomer: `make demo` (the main job) and `make test`.
# Both create .venv/ from a fresh clone when it is missing.
#
# PyTorch: CPU machines get the CPU build. CUDA users pick the wheel index of their CUDA version:
#   make TORCH_INDEX_URL=https://download.pytorch.org/whl/cu124 venv
PYTHON ?= python3
VENV ?= .venv
TORCH_VERSION ?= 2.13.0
TORCH_INDEX_URL ?=
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

SWEEP_STAMP := $(VENV)/.installed-sweep

.PHONY: venv sweep-venv demo test test-compile lint bench mutation clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	bash scripts/install_torch.sh $(PY) "$(TORCH_VERSION)" "$(TORCH_INDEX_URL)"
	$(PY) -m pip install -q -e '.[dev,compare]'
	# robosuite pulls opencv-python beside opencv-python-headless; both own cv2/, so keep one.
	$(PY) -m pip uninstall -q -y opencv-python
	$(PY) -m pip install -q --force-reinstall --no-deps \
	  "opencv-python-headless==$$($(PY) -c 'import importlib.metadata as m; print(m.version("opencv-python-headless"))')"
	$(PY) -c "import cv2, mujoco, dm_control, robosuite, torch, rliable.library; print('installed: torch', torch.__version__, 'mujoco', mujoco.__version__)"
	touch $(STAMP)

venv: $(STAMP)

# Ray for scripts/sweep.py (an optional extra: `make demo` and `make test` do not need it)
$(SWEEP_STAMP): $(STAMP)
	$(PY) -m pip install -q -e '.[dev,sweep]'
	$(PY) -c "import ray; print('installed: ray', ray.__version__)"
	touch $(SWEEP_STAMP)

sweep-venv: $(SWEEP_STAMP)

demo: $(STAMP)
	$(PY) scripts/demo.py --out runs/demo

test: $(STAMP)
	$(PY) -m pytest -q --durations=15

# the torch.compile tests alone: a cold compile takes minutes on a CPU (inductor caches it in /tmp)
test-compile: $(STAMP)
	$(PY) -m pytest -q --compile -m compile

lint: $(STAMP)
	$(VENV)/bin/ruff check envs encoders latent_ecl scripts tests

bench: $(STAMP)
	$(PY) scripts/bench.py --out runs/bench.json

# mutmut over the core modules ([tool.mutmut] in pyproject.toml), each mutant run by the fast tests
# that cover it; not part of CI (it takes hours on 2 cores). `mutmut results` lists the survivors.
mutation: $(STAMP)
	MUJOCO_GL=$${MUJOCO_GL:-egl} OMP_NUM_THREADS=1 $(VENV)/bin/mutmut run --max-children 2
	$(VENV)/bin/mutmut results

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache mutants
