# Every target sets itself up: a fresh clone needs only `make demo` or `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test test-slow lint setup clean test-lerobot openpi-client-venv

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[dev]'
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(BIN)/python -m experiments.demo

test: $(STAMP) openpi-client-venv
	$(BIN)/python -m pytest -q -n 2 --dist loadfile --no-loadscope-reorder -m "not slow"

# The tests marked slow (learning runs, multi-process kill and resume, the 8-device mesh): about
# 383 s on 2 cores with the six heavy cases that joined them on 2026-12-23 (214 s before). CI runs
# them after `make test`.
test-slow: $(STAMP)
	$(BIN)/python -m pytest -q -n 2 --dist loadfile --no-loadscope-reorder -m slow

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

clean:
	rm -rf $(VENV) .pytest_cache

# --- test-lerobot (data pipeline): the LeRobot round trip in its own venv, so that lerobot and
# torch never enter the main one. Slow on a fresh machine: pip resolves a full torch for lerobot.
LEROBOT_VENV := .venv-lerobot
LEROBOT_STAMP := $(LEROBOT_VENV)/.installed

$(LEROBOT_STAMP): pyproject.toml
	test -x $(LEROBOT_VENV)/bin/python || $(PY) -m venv $(LEROBOT_VENV)
	$(LEROBOT_VENV)/bin/python -m pip install -q --upgrade pip
	$(LEROBOT_VENV)/bin/python -m pip install -q -e '.[dev,lerobot]'
	touch $(LEROBOT_STAMP)

# Offline: the test reads only local files; pyav decodes (torchcodec needs system FFmpeg libs).
test-lerobot: $(LEROBOT_STAMP)
	HF_HUB_OFFLINE=1 $(LEROBOT_VENV)/bin/python -m pytest -q tests/test_data_lerobot_compat.py

# --- openpi-client-venv (serving tests): the public openpi client in its own venv, because it pins
# numpy < 2; tests/test_serving_server.py runs it as a separate process, as a robot would.
# openpi-client 0.1.2 imports typing_extensions without declaring it.
OPENPI_VENV := .venv-openpi
OPENPI_STAMP := $(OPENPI_VENV)/.installed

$(OPENPI_STAMP):
	test -x $(OPENPI_VENV)/bin/python || $(PY) -m venv $(OPENPI_VENV)
	$(OPENPI_VENV)/bin/python -m pip install -q openpi-client==0.1.2 typing_extensions
	touch $(OPENPI_STAMP)

openpi-client-venv: $(OPENPI_STAMP)
