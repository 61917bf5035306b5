# Quick start: `make demo` maps the bundled lab; `make test` runs the test suite.
.PHONY: demo test setup lint
setup:
	bash scripts/setup_env.sh
demo: setup
	.venv/bin/python scripts/map_floorplan.py lab.png
test:
	bash scripts/run_tests.sh
lint: setup
	.venv/bin/ruff check . && .venv/bin/ruff format --check .
