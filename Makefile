# Set-up is the same for every target: a .venv with the project and its test extras.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test libusb clean

demo: $(STAMP)
	$(VENV)/bin/spherecmm demo --out demo-out

test: $(STAMP)
	$(PY) -m pytest -q

# open3d links against libusb-1.0 at import time.
libusb:
	@if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then \
	  if [ "$$(id -u)" = "0" ]; then \
	    echo "installing libusb-1.0-0 (needed by open3d)"; \
	    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0) >/dev/null || exit 1; \
	  else \
	    echo "open3d needs libusb-1.0; run: sudo apt-get install -y libusb-1.0-0" >&2; exit 1; \
	  fi; \
	fi

$(STAMP): pyproject.toml | libusb
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test]'
	@touch $(STAMP)

clean:
	rm -rf $(VENV) demo-out
