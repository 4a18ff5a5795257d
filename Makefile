# Two set-up commands for a new user: `make demo` and `make test` (both create .venv when missing).
# They install the pinned, tested versions of constraints.txt; `make constraints` re-resolves them.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
OUT    ?= out
# The ML tools the tests read the output with (Datumaro, supervision, ultralytics), in an environment of
# their own: they need other OpenCV builds than bimlabel's (tests/ml_tools/requirements.txt).
ML_TOOLS := .venv-mltools

.PHONY: demo test bench lint clean constraints

$(VENV)/.installed: pyproject.toml constraints.txt
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -c constraints.txt -e '.[dev]'
	@touch $@

demo: $(VENV)/.installed
	$(VENV)/bin/bimlabel demo --out $(OUT)

$(ML_TOOLS)/.installed: tests/ml_tools/requirements.txt tests/ml_tools/install.sh
	sh tests/ml_tools/install.sh $(ML_TOOLS) $(PYTHON) || \
	  echo "WARNING: the ML tools could not be installed in $(ML_TOOLS); the tests that read the output with them skip"

test: $(VENV)/.installed $(ML_TOOLS)/.installed
	$(VENV)/bin/ruff check .
	$(PY) -m pytest -q $(PYTEST_ARGS)

bench: $(VENV)/.installed
	$(PY) -m bench.run

lint: $(VENV)/.installed
	$(VENV)/bin/ruff check .

# pyproject.toml's ranges resolved afresh in a scratch venv, written below constraints.txt's header
constraints:
	@set -e; scratch=$$(mktemp -d); trap 'rm -rf "$$scratch"' EXIT; \
	$(PYTHON) -m venv "$$scratch"; \
	"$$scratch/bin/python" -m pip install -q --upgrade pip; \
	"$$scratch/bin/python" -m pip install -q -e '.[dev]'; \
	{ sed -n '/^#/p' constraints.txt; "$$scratch/bin/python" -m pip freeze --exclude-editable; } > constraints.txt.new; \
	mv constraints.txt.new constraints.txt

clean:
	rm -rf $(VENV) $(ML_TOOLS) $(OUT) .pytest_cache .ruff_cache
