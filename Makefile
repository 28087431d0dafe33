# AION stack. `make test` creates .venv, installs everything and runs the fast tests.
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
export HF_HUB_OFFLINE := 1
export TRANSFORMERS_OFFLINE := 1
export PYTHONUNBUFFERED := 1

.PHONY: certs help venv test test-all lint demo bench stats embeddings clean run-stack sweep swap train-g train-e train-perception imitate-e train-baseline eval validate episodes figures

help:  ## list the targets
	@grep -E '^[a-z-]+:.*##' $(MAKEFILE_LIST) | sed 's/:.*##/\t/' | expand -t 14

$(PY):
	@command -v $(PYTHON) >/dev/null || { echo "need $(PYTHON) (Python 3.11) on PATH; set PYTHON=..." >&2; exit 1; }
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip

$(STAMP): pyproject.toml | $(PY)
	$(PY) -m pip install -q -e '.[dev]'
	@touch $(STAMP)

venv: $(STAMP)  ## create .venv and install the project with its dev tools

test: $(STAMP)  ## fast test tier (what CI runs)
	$(PY) -m pytest -m "not slow"

test-all: $(STAMP)  ## every test, slow ones included
	$(PY) -m pytest

lint: $(STAMP)  ## ruff and mypy
	$(PY) -m ruff check aion_msgs sim agents services tests bench scripts
	$(PY) -m mypy

demo: $(STAMP)  ## in-process: a few ObjectNav episodes with the scripted policy in test rooms, unseen targets
	$(PY) -m agents.demo

certs: $(STAMP)  ## a CA and a certificate per host and service of TOPOLOGY (default topologies/three-hosts.toml) into certs/ (git-ignored)
	$(PY) -m services.certs --topology $(or $(TOPOLOGY),topologies/three-hosts.toml) --out certs

run-stack: $(STAMP)  ## start sim, perception, policy and flight control; fly episodes in a held-out house; print metrics
	$(PY) -m services.run_stack $(ARGS)

train-g: $(STAMP)  ## A3C training of AION-g in the training rooms (resumes from runs/train-g)
	$(PY) -m agents.train --policy g $(ARGS)

train-e: $(STAMP)  ## A3C training of AION-e in the training houses (resumes from runs/train-e)
	$(PY) -m agents.train --policy e $(ARGS)

train-perception: $(STAMP)  ## the learned detectors, one per class split, on frames rendered from the training scenes (checkpoints/perception/)
	$(PY) -m agents.train_perception --split 18/4 $(ARGS)
	$(PY) -m agents.train_perception --split 14/8 $(ARGS)

imitate-e: $(STAMP)  ## the shipped AION-e: DAgger from the oracle explorer (runs/imitate-e; ARGS="--teacher scripted" for the scripted one)
	$(PY) -m agents.imitate $(ARGS)

train-baseline: $(STAMP)  ## A3C for a Table 2 baseline, ARCH=basemodel|sceneprior|mjo|ssnet (resumes from runs/train-<arch>)
	@test -n "$(ARCH)" || { echo "set ARCH=basemodel|sceneprior|mjo|ssnet" >&2; exit 2; }
	$(PY) -m agents.train --policy g --arch $(ARCH) $(ARGS)

validate: $(STAMP)  ## score the shipped checkpoints and rules on the validation episodes (results/validation/; what picks them)
	$(PY) -m agents.validate $(ARGS)

figures: $(STAMP)  ## redraw every learning-curve PNG under results/ from the training logs kept there
	$(PY) scripts/make_figures.py $(ARGS)

episodes: $(STAMP)  ## regenerate the committed test and validation episode lists (data/episodes/)
	$(PY) scripts/make_episode_lists.py

eval: $(STAMP)  ## Tables 2-5, trajectory figures and results/perception.md (QUICK=1: a small seeded subset)
	$(PY) -m agents.evaluate $(if $(QUICK),--quick) $(ARGS)
	$(PY) -m agents.eval_perception $(if $(QUICK),--frames-rooms 200 --frames-houses 90)

sweep: $(STAMP)  ## episodes at 0-800 ms injected latency (lockstep), or over a topology link (--link-delay-ms); CSV/JSON, plots in runs/sweep
	$(PY) -m services.sweep $(ARGS)

IMPL ?= aion
SERVICE ?= policy
MAVLINK ?= 14641
SWAP_ARGS.policy = --impl $(IMPL)
SWAP_ARGS.perception =
SWAP_ARGS.flight_control = --mavlink-url udpin://127.0.0.1:$(MAVLINK)
swap: $(STAMP)  ## start another instance into a running stack; it takes over (SERVICE=policy|perception|flight_control, IMPL=aion, NS, ZENOH, MAVLINK)
	@case "$(SERVICE)" in policy|perception|flight_control) ;; *) echo "SERVICE=$(SERVICE): unknown; valid: policy, perception, flight_control" >&2; exit 2;; esac
	@echo "starting $(SERVICE) instance $(SERVICE)-$$PPID ($(strip $(SWAP_ARGS.$(SERVICE)))) into namespace $(or $(NS),aion) at $(or $(ZENOH),tcp/127.0.0.1:17447)"
	$(PY) -m services.$(SERVICE) --instance $(SERVICE)-$$PPID $(SWAP_ARGS.$(SERVICE)) $(if $(NS),--ns $(NS)) --connect $(or $(ZENOH),tcp/127.0.0.1:17447)

bench: $(STAMP)  ## simulator throughput, stack latency, lockstep speed and training throughput against their references
	$(PY) bench/sim_throughput.py
	$(PY) bench/stack_latency.py
	$(PY) bench/lockstep_speed.py
	$(PY) bench/train_throughput.py

stats: $(STAMP)  ## difficulty statistics of the generated rooms and houses
	$(PY) -m sim.stats

embeddings: $(STAMP)  ## regenerate agents/data/class_embeddings.npz from the offline MiniLM model
	$(PY) scripts/make_embeddings.py

clean:  ## remove the venv and caches
	rm -rf $(VENV) .cache .pytest_cache .mypy_cache .ruff_cache .hypothesis
