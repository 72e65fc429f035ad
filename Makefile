# ntp_lite — the two entry points are `make reproduce` and `make test`.
# Each creates or refreshes .venv from environment/requirements.txt by itself.
PYTHON ?= python3.11
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.ntp_lite-installed
export PATH := $(abspath $(VENV))/bin:$(PATH)
export MUJOCO_GL ?= egl

.PHONY: venv reproduce test demo lint bench book media clean

$(STAMP): environment/requirements.txt pyproject.toml
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "need $(PYTHON) (set PYTHON=...)"; exit 1; }
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -r environment/requirements.txt
	$(PY) -m pip install --quiet --no-deps -e .
	# mediapy looks for `ffmpeg` on PATH: expose the binary that imageio-ffmpeg ships
	ln -sf "$$($(PY) -c 'import imageio_ffmpeg; print(imageio_ffmpeg.get_ffmpeg_exe())')" $(VENV)/bin/ffmpeg
	touch $(STAMP)

venv: $(STAMP)

## main job: the `default` preset end to end (writes under runs/default)
reproduce: $(STAMP)
	$(PY) -m ntp_lite reproduce --preset default --out runs/default

## whole test suite, notebooks included, in tiny mode, two workers
test: $(STAMP)
	NTP_LITE_TINY=1 $(PY) -m pytest -n 2 --dist loadfile --nbmake tests notebooks

lint: $(STAMP)
	$(PY) -m ruff check ntp_lite tests notebooks

bench: $(STAMP)
	$(PY) -m ntp_lite bench all

## the one-minute look: teacher and shipped student on one command, a GIF under runs/demo/ and their tracking errors
demo: $(STAMP)
	$(PY) -m ntp_lite demo --out runs

## the README's picture: the demo's GIF, written where the README shows it
media: $(STAMP)
	$(PY) -m ntp_lite demo --video notebooks/media/walk.gif

## every notebook executed and rendered to HTML with its outputs under runs/book/ (BOOK_TINY=0: default preset;
## BOOK_OUT=docs/book: the book the repository keeps); the math is MathML, so the pages read offline
BOOK_TINY ?= 1
BOOK_OUT ?= runs/book
book: $(STAMP)
	NTP_LITE_TINY=$(BOOK_TINY) $(PY) -m ntp_lite.book --out $(BOOK_OUT) notebooks/0*.ipynb

clean:
	rm -rf runs .pytest_cache
