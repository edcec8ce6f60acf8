# One command to set up and run the service, one to run the tests.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: setup serve test test-fast lint bench clean proto constraints

$(BIN)/vinn: pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q torch==2.13.0   # the CPU build; see README
	$(BIN)/pip install -q -e '.[test]'
	touch $(BIN)/vinn

setup: $(BIN)/vinn

serve: setup
	$(BIN)/vinn serve

test: setup
	$(BIN)/python -m pytest -q

# the suite without its slow tests and those that fetch outside tools (pytest -m, see pyproject.toml)
test-fast: setup
	$(BIN)/python -m pytest -q -m "not slow and not external"

lint: setup
	$(BIN)/ruff check .

bench: setup
	$(BIN)/vinn bench train

clean:
	rm -rf $(VENV) *.egg-info .pytest_cache

# Regenerate the gRPC code from protos/ (committed, so that installs need no protoc).
proto: setup
	$(BIN)/python -m grpc_tools.protoc -Iprotos --python_out=vinn/gen --grpc_python_out=vinn/gen \
		--pyi_out=vinn/gen protos/vinn/v1/vinn.proto
	sed -i 's/^from vinn.v1 import vinn_pb2/from . import vinn_pb2/' vinn/gen/vinn/v1/vinn_pb2_grpc.py

# Pin what the image installs (deploy/constraints.txt) from a clean install of the runtime
# dependencies: after changing them in pyproject.toml.
constraints:
	rm -rf /tmp/vinn-constraints && $(PY) -m venv /tmp/vinn-constraints
	/tmp/vinn-constraints/bin/pip install -q torch==2.13.0 && /tmp/vinn-constraints/bin/pip install -q '.[usd]'
	( echo "# What the image installs, pinned: the runtime closure of pyproject.toml from a clean"; \
	  echo "# install (\`make constraints\` writes it again). torch comes from TORCH_PIP_ARGS."; \
	  /tmp/vinn-constraints/bin/pip freeze | grep -v -i '^vinn' | sed 's/^torch==2.13.0+cpu$$/torch==2.13.0/' ) > deploy/constraints.txt
