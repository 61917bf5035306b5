# Shortcuts for the README's quick start: `make demo` maps the bundled lab; `make test` runs the tests.
.PHONY: demo test setup lint
setup:
	bash scripts/setup_env.sh
demo:
	bash scripts/demo.sh
test:
	bash scripts/run_tests.sh
lint: setup
	.venv/bin/ruff check . && .venv/bin/ruff format --check .
