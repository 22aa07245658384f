# Set-up is part of every target: .venv is created and the project installed (with its
# test extra) when missing or when pyproject.toml is newer than the last install.
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
PYTHON ?= python3

.PHONY: test test-ardupilot test-px4 demo evaluate bench lint clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check -e '.[test]'
	touch $(STAMP)

lint: $(STAMP)
	$(VENV)/bin/ruff check .

test: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/pytest -q -n 2 --durations=10

# Real ArduCopter SITL (../shared/ardupilot-sitl/, or ARDUPILOT_SITL=path): real time,
# one boot (~42 s) and a few short flights, under 15 minutes.
ARDUPILOT_SITL ?= $(abspath ../shared/ardupilot-sitl/arducopter-sitl)
test-ardupilot: $(STAMP)
	ARDUPILOT_SITL=$(ARDUPILOT_SITL) $(VENV)/bin/pytest -q -s --durations=12 -m ardupilot_sitl \
		tests/test_ardupilot_sitl.py

# Real PX4 SITL with SIH physics (../shared/px4-sitl/, or PX4_SITL=path): real time, one
# boot (~25 s) and a few short flights, under 15 minutes.
PX4_SITL ?= $(abspath ../shared/px4-sitl/px4-sitl)
test-px4: $(STAMP)
	PX4_SITL=$(PX4_SITL) $(VENV)/bin/pytest -q -s --durations=12 -m px4_sitl \
		tests/test_px4_sitl.py

demo: $(STAMP)
	$(VENV)/bin/offboard demo --profile mission_profiles/aggressive_circle.toml --json out/demo.json
	$(VENV)/bin/offboard evaluate --profile mission_profiles/aggressive_circle.toml \
		--seeds 3 --controllers pid,tc_eso,proposed --json out/evaluate.json --plots out/plots

bench: $(STAMP)
	$(VENV)/bin/offboard bench --campaign --json out/bench.json

clean:
	rm -rf $(VENV) out build *.egg-info
