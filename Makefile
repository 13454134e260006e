# voxsim: one command per job. See README.md.
#   make deps    install the system libraries a fresh Debian machine lacks
#   make build   build every tool (optimized)
#   make test    the whole test suite
#   make demo    run the muscle and chair pipelines on built-in phantom data
#   make bench   benchmarks -> bench/results.json and bench/REPORT.md
#   make golden  regenerate golden files in fixtures/ (on purpose only)
#   make fuzz    the long mutation suite -> docs/reliability.md
#   make lint    rustfmt check and clippy with warnings as errors

SHELL := /bin/bash
.DELETE_ON_ERROR:
# Keep every stage output (pattern-rule intermediates too): they are the
# files users inspect.
.SECONDARY:
.SUFFIXES:

CARGO ?= cargo
# The dev profile is optimized (see Cargo.toml); tests and pipelines share it,
# so one build serves both (`make bench` too; PROFILE=release for another).
PROFILE ?= dev
BIN ?= $(CURDIR)/target/$(if $(filter dev,$(PROFILE)),debug,$(PROFILE))
OUT ?= out
STAMP := target/.deps-ok

.PHONY: all deps build tools test test-checked demo bench golden fuzz lint clean muscle chair

all: build

# System packages the build needs (Debian names); installed only when missing.
DEB_PACKAGES := libhdf5-dev libarpack2-dev pkg-config libclang-dev

deps: $(STAMP)
$(STAMP):
	@missing=""; for p in $(DEB_PACKAGES); do \
	  dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  echo "make deps: installing$$missing"; \
	  SUDO=""; [ "$$(id -u)" = 0 ] || SUDO=sudo; \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq $$missing; \
	else echo "make deps: system packages present"; fi
	@command -v cargo >/dev/null || { echo "make deps: cargo not found; install Rust (rustup)"; exit 1; }
	@mkdir -p target && touch $@

build: deps
	$(CARGO) build --profile $(PROFILE) --bins

# Pipeline stages depend on the tools order-only: they must exist, but a
# rebuilt tool does not by itself re-run finished stages.
# NO_BUILD=1 (used by the test suite, which has built the tools already)
# skips cargo.
tools: $(if $(NO_BUILD),,build)

test: deps
	$(CARGO) test --workspace --profile $(PROFILE)

# The library tests with overflow checks and debug assertions on (CI).
test-checked: deps
	$(CARGO) test -p voxsim --lib --profile test-checked

# Regenerate the golden files (fixtures/golden, fixtures/render) on purpose (after a
# deliberate change of results); never part of `make test`.
golden: deps
	VOXSIM_UPDATE_GOLDEN=1 $(CARGO) test --profile $(PROFILE) --test cli golden
	VOXSIM_UPDATE_GOLDEN=1 $(CARGO) test --profile $(PROFILE) -p voxsim --lib render::tests::golden_images

# The mutation suite at full size (make test runs 200 variants a schema):
# every schema's golden files corrupted FUZZ_VARIANTS ways, through every
# tool that reads them; rewrites the table in docs/reliability.md.
FUZZ_VARIANTS ?= 1000
fuzz: deps
	VOXSIM_FUZZ_VARIANTS=$(FUZZ_VARIANTS) VOXSIM_FUZZ_REPORT=$(CURDIR)/docs/reliability.md \
	  $(CARGO) test --profile $(PROFILE) --test cli hardening::mutation_suite -- --nocapture

lint: deps
	$(CARGO) fmt --all -- --check
	$(CARGO) clippy --workspace --all-targets -- -D warnings

clean:
	$(CARGO) clean
	rm -rf $(OUT)

# Stage settings. A stage's prerequisites end with
# $$(call settings,FILE,VARIABLES): FILE holds NAME=value of each variable
# named (the stage's program and options) and is rewritten only when one
# changes, so `make chair CHAIR_SIM_FLAGS=...` re-runs the simulation and
# what depends on it, and nothing else. Second expansion evaluates it only
# for the targets make considers (no % in it: pattern rules would put the
# stem there).
# A dry run (make -n) writes nothing: a changed or missing settings file is
# then stood in for by the always-out-of-date .settings-changed, so the run
# shows the stage that would re-run and the next real run still sees the
# change.
.SECONDEXPANSION:
DRY_RUN := $(findstring n,$(firstword -$(MAKEFLAGS)))
settings = $(shell f='$(1)'; t='$(subst ','\'',$(foreach v,$(2),$(v)=$($(v))))'; \
  if [ -f "$$f" ] && [ "$$(cat "$$f")" = "$$t" ]; then printf '%s' "$$f"; \
  elif [ -n "$(DRY_RUN)" ]; then printf '%s' .settings-changed; \
  else mkdir -p "$$(dirname "$$f")"; printf '%s\n' "$$t" > "$$f"; printf '%s' "$$f"; fi)
.PHONY: .settings-changed
.settings-changed: ;

include pipelines/muscle.mk
include pipelines/chair.mk
include pipelines/bench.mk

demo: muscle chair
