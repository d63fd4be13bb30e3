# ReSteer-LCM build. `make` installs system packages (Debian/Ubuntu, as root),
# creates .venv with the pinned Python requirements, generates LCM code and
# builds the sim daemon. `make test` runs the tests, `make demo` the demo, `make data` re-makes the
# bundled checkpoints' kind of training datasets, byte for byte (data/SHA256SUMS).
SHELL := /bin/bash
PY_BOOT ?= python3
VENV := .venv
PY := $(VENV)/bin/python
BUILD := build
LCMGEN := $(BUILD)/lcmgen
LCM_PREFIX = $(shell $(PY) -c 'import lcm,os;print(os.path.dirname(lcm.__file__))' 2>/dev/null)/..
APT_PKGS := libmujoco-dev libeigen3-dev libopencv-dev libegl-dev libegl-mesa0 libgl1-mesa-dri \
            libglib2.0-dev pkg-config g++ make iproute2 util-linux tmux
CXXFLAGS ?= -O2 -g -Wall -Wextra -Wno-unused-parameter
SIM := $(BUILD)/resteer-sim
# MuJoCo 2.2.2 library: the PyPI wheel's build (AVX, ~1.6x faster than Debian's; same version and
# ABI, compiled against Debian's 2.2.2 headers). `make MUJOCO_LIB=debian` links Debian's instead.
MUJOCO_LIB ?= wheel
MJ_WHEEL_LIB := $(BUILD)/mujoco/libmujoco.so.2.2.2
ifeq ($(MUJOCO_LIB),wheel)
  MJ_DEP := $(MJ_WHEEL_LIB)
  MJ_LINK := -L$(BUILD)/mujoco -l:libmujoco.so.2.2.2 -Wl,-rpath,'$$ORIGIN/mujoco'
else
  MJ_DEP :=
  MJ_LINK := -lmujoco
endif
# netns wrapper: private loopback with a multicast route, so udpm traffic never leaves the host
NETNS := unshare --net sh -c 'ip link set lo up && ip route add 224.0.0.0/4 dev lo && exec "$$@"' sh

.PHONY: all deps test demo demo-scripted bench resteer resteer-full data clean ray
all: $(SIM) $(BUILD)/zero-client $(BUILD)/decode-check $(BUILD)/.pyready

deps: $(BUILD)/.apt $(VENV)/.ready

$(BUILD)/.apt:
	@mkdir -p $(BUILD)
	@missing=$$(for p in $(APT_PKGS); do dpkg -s $$p >/dev/null 2>&1 || echo $$p; done); \
	if [ -n "$$missing" ]; then \
	  echo "installing system packages: $$missing" >&2; \
	  if [ "$$(id -u)" = 0 ]; then SUDO=; else SUDO=sudo; fi; \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq --no-install-recommends $$missing >/dev/null; \
	fi
	@touch $@

$(VENV)/.ready: requirements.txt $(BUILD)/.apt
	test -x $(PY) || $(PY_BOOT) -m venv $(VENV)
	$(PY) -m pip install -q --disable-pip-version-check -r requirements.txt
	$(PY) -m pip install -q --disable-pip-version-check --no-deps openpi-client==0.1.2
	@touch $@

# generated LCM code (C++ headers + python package `resteer`), and a .pth so tools import it;
# the C++ decoders get length checks before every allocation (lcmtypes/harden_cpp.py)
$(BUILD)/.lcmgen: $(VENV)/.ready $(wildcard lcmtypes/*.lcm) lcmtypes/harden_cpp.py lcmtypes/lcm_safe.hpp
	rm -rf $(LCMGEN) && mkdir -p $(LCMGEN)/cpp $(LCMGEN)/python
	$(VENV)/bin/lcm-gen -x --cpp-hpath $(LCMGEN)/cpp lcmtypes/*.lcm
	$(PY) lcmtypes/harden_cpp.py $(LCMGEN)/cpp/resteer
	$(VENV)/bin/lcm-gen -p --ppath $(LCMGEN)/python lcmtypes/*.lcm
	@touch $@

$(BUILD)/.pyready: $(BUILD)/.lcmgen
	printf '%s\n%s\n%s\n' "$(CURDIR)/$(LCMGEN)/python" "$(CURDIR)/tools" "$(CURDIR)" > \
	  $$($(PY) -c 'import sysconfig;print(sysconfig.get_paths()["purelib"])')/resteer_lcm.pth
	@touch $@

$(MJ_WHEEL_LIB): $(VENV)/.ready
	rm -rf $(BUILD)/mujoco-wheel && mkdir -p $(BUILD)/mujoco-wheel $(BUILD)/mujoco
	$(PY) -m pip download -q --disable-pip-version-check --no-deps --python-version 3.10 \
	  --platform manylinux2014_x86_64 --only-binary=:all: mujoco==2.2.2 -d $(BUILD)/mujoco-wheel
	cd $(BUILD)/mujoco-wheel && $(abspath $(PY)) -c "import zipfile,glob; zipfile.ZipFile(glob.glob('*.whl')[0]).extract('mujoco/libmujoco.so.2.2.2', '.')"
	mv $(BUILD)/mujoco-wheel/mujoco/libmujoco.so.2.2.2 $@ && rm -rf $(BUILD)/mujoco-wheel

$(SIM): $(wildcard sim/*.cc) $(wildcard sim/*.h) $(BUILD)/.lcmgen $(BUILD)/.apt $(MJ_DEP)
	$(CXX) -std=c++17 $(CXXFLAGS) -I$(LCMGEN)/cpp -I$(LCM_PREFIX)/include -I/usr/include/eigen3 \
	  $$(pkg-config --cflags opencv4) $(wildcard sim/*.cc) -o $@ \
	  -L$(LCM_PREFIX)/lib -Wl,-rpath,$(abspath $(LCM_PREFIX)/lib) -llcm $(MJ_LINK) \
	  -lopencv_imgcodecs -lopencv_core -lEGL -lpthread

# bench/sim_throughput.py's driver: the lightest zero-action LCM client
$(BUILD)/zero-client: bench/zero_client.cc sim/channels.h $(BUILD)/.lcmgen $(BUILD)/.apt
	$(CXX) -std=c++17 $(CXXFLAGS) -I$(LCMGEN)/cpp -I$(LCM_PREFIX)/include bench/zero_client.cc -o $@ \
	  -L$(LCM_PREFIX)/lib -Wl,-rpath,$(abspath $(LCM_PREFIX)/lib) -llcm

# tests/test_decoders.py's driver: every generated C++ decoder on any bytes
$(BUILD)/decode-check: tests/decode_check.cc $(BUILD)/.lcmgen $(BUILD)/.apt
	$(CXX) -std=c++17 $(CXXFLAGS) -I$(LCMGEN)/cpp -I$(LCM_PREFIX)/include tests/decode_check.cc -o $@

test: all
	$(NETNS) $(PY) -m pytest -q tests

# optional: Ray for tools/ray_eval.py (shards as Ray tasks; tests/test_ray.py skips without it); not part of all/test
RAY_VERSION := 2.60.0
ray: $(VENV)/.ready
	$(PY) -m pip install -q --disable-pip-version-check ray==$(RAY_VERSION)

# optional: the real lerobot (LeRobotDataset, its v2.1 -> v3.0 converter, pyarrow) for tools/export_lerobot.py and
# tests/test_export_lerobot.py (skipped without it); never part of all/test. Its own venv: lerobot 0.6.1 needs
# Python >= 3.12, torch < 2.12 and numpy < 2.3, the main venv has 3.11, torch 2.15, numpy 2.4. ~5 min, 5.4 GB
# (PyPI's torch brings the CUDA libraries); docs/openpi.md.
LEROBOT_VENV := .venv-lerobot
LEROBOT_VERSION := 0.6.1
.PHONY: lerobot
lerobot: $(LEROBOT_VENV)/.ready
$(LEROBOT_VENV)/.ready:
	@py=$$(for p in $(LEROBOT_PY_BOOT) python3.13 python3.12 $(HOME)/.pyenv/versions/3.1[2-9]*/bin/python3; do \
	  $$p -c 'import sys; assert sys.version_info >= (3, 12)' 2>/dev/null && { echo $$p; break; }; done); \
	test -n "$$py" || { echo "make lerobot: needs Python >= 3.12 (set LEROBOT_PY_BOOT)" >&2; exit 1; }; \
	test -x $(LEROBOT_VENV)/bin/python || $$py -m venv $(LEROBOT_VENV)
	echo '*' > $(LEROBOT_VENV)/.gitignore   # never committed (as Python 3.13's venv does it)
	$(LEROBOT_VENV)/bin/pip install -q --disable-pip-version-check "lerobot[dataset]==$(LEROBOT_VERSION)" zstandard==0.26.0
	$(LEROBOT_VENV)/bin/pip install -q --disable-pip-version-check --no-deps openpi-client==0.1.2
	@touch $@

# the main job: quick-protocol steerability of the bundled base, ReSteer and ReSteer-X side by side
demo: all
	@$(NETNS) $(PY) tools/compare_policies.py --checkpoints ckpt/base/policy,ckpt/resteer/policy,ckpt/resteer_x/policy \
	  --labels base,ReSteer,ReSteer-X --out runs/demo

# a scripted pick-and-place through the daemon, predicates per step, rendered frames
demo-scripted: all
	$(NETNS) $(PY) tools/scripted_demo.py

bench: all
	$(NETNS) $(PY) bench/sim_throughput.py

# the whole ReSteer loop from scratch (tools/resteer_loop.py): quick preset (<= 20 min), paper-scale preset
resteer: all
	$(NETNS) $(PY) tools/resteer_loop.py --preset quick

resteer-full: all
	$(NETNS) $(PY) tools/resteer_loop.py --preset full

# the bundled checkpoints' training datasets, re-made deterministically (~8 min on 2 cores): each step is
# skipped when its dataset exists, and collect_demos / steergen resume an interrupted run where it stopped;
# then their sha256 must equal data/SHA256SUMS (the same episodes give the same bytes)
DATASETS := data/demos_v4.rsd.zst data/demos_v4_pp.rsd.zst data/demos_v4_td.rsd.zst \
            data/steergen_follow_v4/steergen.rsd.zst
data: $(DATASETS)
	cd data && sha256sum -c SHA256SUMS

data/demos_v4.rsd.zst: | all
	$(NETNS) $(PY) tools/collect_demos.py --per-task 50 --out data/demos_v4
	$(PY) tools/log_to_dataset.py data/demos_v4 --out $@

data/demos_v4_pp.rsd.zst: | all
	$(NETNS) $(PY) tools/collect_demos.py --per-task 250 --seed-base 500 --tasks push_plate_to_front_of_stove \
	  --out data/demos_v4_pp
	$(PY) tools/log_to_dataset.py data/demos_v4_pp --out $@

data/demos_v4_td.rsd.zst: | all
	$(NETNS) $(PY) tools/collect_demos.py --per-task 50 --seed-base 500 --expert-seed 2 \
	  --tasks open_top_drawer_put_bowl_inside --out data/demos_v4_td
	$(PY) tools/log_to_dataset.py data/demos_v4_td --out $@

data/steergen_follow_v4/steergen.rsd.zst: | all data/demos_v4.rsd.zst
	$(NETNS) $(PY) tools/steergen.py --demos data/demos_v4.rsd.zst --steps 0:50:5 --follow-target --threads 2 \
	  --out data/steergen_follow_v4

clean:
	rm -rf $(BUILD)
