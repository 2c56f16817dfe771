# One entry point for every job. `make dataset CITY=helsinki` and `make test` work on a fresh clone:
# the first call creates .venv and installs the project; later calls reinstall only when pyproject.toml changes.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
CITY   ?= helsinki
STAGES ?=
# Where `dataset` and `train-data` find the cities' OSM extracts offline: the copies the tests use (each is
# checked against its recipe's sha256; one not there is downloaded from the recipe's pinned URL).
OSM_DIR ?= $(or $(HMP_OSM_DIR),tests/fixtures/osm)
PYTEST_ARGS ?=

.PHONY: setup dataset splits train-data loco-splits train evaluate reproduce status tileserver tileserver-carto tileserver-carto-stop test test-slow test-carto lint bench clean

setup: $(STAMP)

$(STAMP): pyproject.toml Makefile
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	PYTHONWARNINGS=ignore::UserWarning $(PY) -m pip install --quiet -e '.[hmp,onnx,dev]'  # no setuptools banner on editable installs
	@touch $(STAMP)

dataset: $(STAMP)
	HMP_OSM_DIR=$(OSM_DIR) $(PY) -m pipeline run $(CITY) $(if $(STAGES),--stages $(STAGES))

# make splits CITY=helsinki [SEED=1] [TRAIN=0.8 VAL=0.1 TEST=0.1] [BY=episode], or CITIES="helsinki kotka"
splits: $(STAMP)
	$(PY) -m pipeline splits $(or $(CITIES),$(CITY)) $(if $(SEED),--seed $(SEED)) $(if $(TRAIN),--train $(TRAIN)) \
		$(if $(VAL),--val $(VAL)) $(if $(TEST),--test $(TEST)) $(if $(BY),--by $(BY))

# Training and evaluation on frozen shards. `make train-data` builds every training city (the whole of
# Liechtenstein takes about 40 min on 2 cores, the rest a few minutes) and draws two joint splits tables,
# grouped by map, each with a card of all cities (README.md beside it):
# - $(TRAIN_DATA)/splits: the splits every decision and network is made on. Each city is dealt on its own
#   (VAL_SHARE, TEST_SHARE and TRAIN_SHARE of its episodes, adding up to 1), no city holds more than half of val or of test, HOLD_OUT is
#   labelled `unseen` whole (the unseen-city test), and no map of the retired table's test split is in test.
# - $(TRAIN_DATA)/retired-splits: the splits before 2026-12-24 (test 1 000, val 300, seed 0), on which
#   protocol choices were made by test SR; kept so that its test maps can be kept out (reports/history/).
TRAIN_CITIES ?= helsinki kotka andorra london monaco moscow munich stockholm liechtenstein-country
TRAIN_DATA ?= data/train-data
HOLD_OUT ?= munich
VAL_SHARE ?= 0.15
TEST_SHARE ?= 0.15
TRAIN_SHARE ?= 0.7
SPLITS_SEED ?= 1
DATA   ?= $(foreach c,$(TRAIN_CITIES),data/$(c)/shards)
SPLITS ?= $(TRAIN_DATA)/splits/splits.parquet
RETIRED_SPLITS := $(TRAIN_DATA)/retired-splits/splits.parquet
CONFIG ?= configs/protocol.toml
VARIANT ?= hmp-drl
RUN    ?= runs/$(basename $(notdir $(CONFIG)))-$(VARIANT)

SPLITS_DRAW = $(TRAIN_CITIES) --stratify city --max-city-share 0.5 --hold-out $(HOLD_OUT) --test $(TEST_SHARE) \
	--val $(VAL_SHARE) --train $(TRAIN_SHARE) --seed $(SPLITS_SEED) --fresh-from $(RETIRED_SPLITS)

train-data: $(STAMP)
	$(foreach c,$(TRAIN_CITIES),HMP_OSM_DIR=$(OSM_DIR) $(PY) -m pipeline run $(c) &&) \
	$(PY) -m pipeline splits $(TRAIN_CITIES) --test 1000 --val 300 --train 1.0 --seed 0 --out $(dir $(RETIRED_SPLITS)) && \
	$(PY) -m pipeline splits $(SPLITS_DRAW) --out $(TRAIN_DATA)/splits

# make loco-splits LEAVE_OUT=london: the same table with LEAVE_OUT's train and val episodes set aside
# (`reserved`; its test stays test), in $(TRAIN_DATA)/loco-<city>/: a leave-one-city-out network trains
# with SPLITS=$(TRAIN_DATA)/loco-<city>/splits.parquet and is measured on the city with SPLIT=reserved.
loco-splits: $(STAMP)
	@test -n "$(LEAVE_OUT)" -a "$(filter $(LEAVE_OUT),$(TRAIN_CITIES))" = "$(LEAVE_OUT)" || \
		{ echo "usage: make loco-splits LEAVE_OUT=<one of: $(filter-out $(HOLD_OUT),$(TRAIN_CITIES))>"; exit 2; }
	$(PY) -m pipeline splits $(SPLITS_DRAW) --leave-out $(LEAVE_OUT) --out $(TRAIN_DATA)/loco-$(LEAVE_OUT)

# make train [CONFIG=configs/protocol.toml] [VARIANT=hmp-drl|eb-cadrl|sarl] [RUN=runs/protocol-hmp-drl] [JOBS=N] [DATA=... SPLITS=...]
train: $(STAMP)
	$(PY) -m hmp train --config $(CONFIG) --variant $(VARIANT) --data $(DATA) --splits $(SPLITS) --out $(RUN) $(if $(JOBS),--jobs $(JOBS))

# make evaluate POLICIES="orca path hmp-drl=runs/small-hmp-drl/best.pt" [SPLIT=test] [AGENTS=12|3] [EPISODES=N] [CROWDS=N] [COMPARE=hmp-drl]
evaluate: $(STAMP)
	$(PY) -m hmp evaluate --data $(DATA) --splits $(SPLITS) --split $(or $(SPLIT),test) \
		--policies $(or $(POLICIES),orca path) $(if $(AGENTS),--agents $(AGENTS)) \
		$(if $(EPISODES),--episodes $(EPISODES)) $(if $(CROWDS),--crowds $(CROWDS)) $(if $(COMPARE),--compare $(COMPARE)) \
		--out $(or $(OUT),runs/eval-$(or $(SPLIT),test))

# make reproduce [PROTOCOL=configs/protocol.toml] [JOBS=N] [EPISODES=N] [CROWDS=N]: the faithful SARL and
# EB-CADRL (configs/baselines/ over the protocol), HMP-DRL, the R_cp = 0 ablation (the ABLATION overlay,
# [reward] checkpoint = 0, over the protocol) and the path-informed sarl-path and eb-cadrl-path, trained into
# runs/ with the test and unseen splits sealed (nothing that trains or selects can read them), diagnosed on
# val; then the frozen networks evaluated on test (12 and 3 agents) and on the unseen cities, and
# reports/README.md's generated tables rewritten, with the kept weights in reports/models/. Run it again to
# resume. Networks shipped there (with their config and dataset) are not trained again. ONLY="hmp-drl sarl"
# trains and ships just those, evaluating nothing. LOCO: the leave-one-city-out cities, each an HMP-DRL
# trained without its train and val episodes (hmp-drl-loco-<city>) and measured on them.
PROTOCOL ?= configs/protocol.toml
ABLATION ?= configs/ablations/no-checkpoint-reward.toml
LOCO ?= london monaco
reproduce: $(STAMP)
	$(PY) -m hmp reproduce --protocol $(PROTOCOL) --ablation $(ABLATION) --data $(DATA) --splits $(SPLITS) \
		$(if $(JOBS),--jobs $(JOBS)) $(if $(EPISODES),--episodes $(EPISODES)) $(if $(CROWDS),--crowds $(CROWDS)) \
		$(if $(ONLY),--only $(ONLY)) $(if $(LOCO),--leave-one-out $(LOCO))

status: $(STAMP)
	$(PY) -m pipeline status $(CITY)

tileserver: $(STAMP)
	$(PY) -m pipeline.tileserver --osm $(OSM) --port $(or $(PORT),8080)

# The real openstreetmap-carto stack (Debian packages, as root): make tileserver-carto OSM=file.osm.pbf [PORT=8080]
tileserver-carto: $(STAMP)
	@test -n "$(OSM)" || { echo "usage: make tileserver-carto OSM=<file.osm.pbf> [PORT=8080]"; exit 2; }
	$(PY) -m pipeline.tileserver.carto up --osm $(OSM) --port $(or $(PORT),8080)

tileserver-carto-stop: $(STAMP)
	$(PY) -m pipeline.tileserver.carto down

test: $(STAMP)
	$(PY) -m pytest $(PYTEST_ARGS)

test-slow: $(STAMP)
	$(PY) -m pytest -m slow $(PYTEST_ARGS)

test-carto: $(STAMP)
	$(PY) -m pytest -m carto $(PYTEST_ARGS)

lint: $(STAMP)
	$(PY) -m ruff check pipeline hmp tests bench
	$(PY) -m ruff format --check pipeline hmp tests bench
	$(PY) -m mypy

bench: $(STAMP)
	$(PY) bench/fetch.py
	$(PY) bench/classify.py
	$(PY) bench/astar.py
	$(PY) bench/dataset.py

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
