# Two commands do all the set-up on a fresh machine:
#   make dry-run   # HIL dry run: the fake robot over DDS on loopback, the bundled default policy
#   make test      # the test suite
# Both create .venv on first use (Python >= 3.11) and install masq-deploy into it.

PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
ARGS ?=

.PHONY: dry-run test bench example clean

$(STAMP): pyproject.toml constraints.txt masq_deploy/drivers/go2/_wire.c masq_deploy/runtime/_estimate.c masq_deploy/safety/_limits.c
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -c constraints.txt -e '.[export,import,test]'
	touch $(STAMP)

dry-run: $(STAMP)
	$(BIN)/masq-deploy dry-run --auto --duration 8 $(ARGS)

example: $(STAMP)
	$(BIN)/masq-deploy export examples/masq_example/actor.pt --spec examples/masq_example/spec.toml -o runs/example.onnx
	$(BIN)/masq-deploy inspect runs/example.onnx

# pytest exits 5 when it collected no test: that is a failure here, not a pass.
test: $(STAMP)
	@$(BIN)/python -m pytest $(ARGS); rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "error: pytest collected no tests" >&2; exit 1; fi; exit $$rc

bench: $(STAMP)
	@for b in benchmarks/*.py; do echo "== $$b"; $(BIN)/python $$b || exit 1; done

clean:
	rm -rf $(VENV) runs build *.egg-info
