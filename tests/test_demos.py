"""Demonstration collection: logs, resume, replay with lcm-logplayer, lcm-logger
recordings, unknown task names, and byte-identical datasets from the same seeds."""
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import zstandard
from conftest import bus_url, sim_daemon

import collect_demos
import dataset
import lcmlog
import log_to_dataset
from cli import UserError
from simbus import Bus, channel_type

TASKS2 = "put_bowl_on_plate,turn_on_stove"
# the real binaries (the .venv/bin scripts are wrappers that do not pass signals on)
LCM_BIN = Path(__import__("lcm").__file__).resolve().parent.parent / "bin"


def collect(out, url, **kw):
    args = collect_demos.Args(out=str(out), per_task=1, tasks=TASKS2, lcm_url=url, sim_id="test-sim", **kw)
    assert collect_demos.main(args) == 0
    return sorted(Path(out).rglob("*.lcmlog.zst"))


def convert(inputs, out):
    log_to_dataset.main(log_to_dataset.Args(inputs=[str(i) for i in inputs], out=str(out)))
    return out


def test_collect_resume_replay_and_logger(tmp_path):
    url = bus_url()
    with sim_daemon(url, "--envs", 2):
        logger = subprocess.Popen([str(LCM_BIN / "lcm-logger"), "-l", url, "-f",
                                   str(tmp_path / "live.lcmlog")], stdout=subprocess.DEVNULL)
        time.sleep(0.3)
        logs = collect(tmp_path / "a", url)
        time.sleep(0.5)
        logger.terminate()
        logger.wait()
        manifest = (tmp_path / "a" / "manifest.json").read_text()
        assert len(logs) == 2, logs
        # resume: nothing left to do, nothing rewritten
        mtimes = [p.stat().st_mtime_ns for p in logs]
        assert collect(tmp_path / "a", url) == logs
        assert [p.stat().st_mtime_ns for p in logs] == mtimes
        assert (tmp_path / "a" / "manifest.json").read_text() == manifest
    # the live lcm-logger recording converts to the same frames as the collector's logs
    a = dataset.load(str(convert([tmp_path / "a"], tmp_path / "a.rsd.zst")))[0]
    live = dataset.load(str(convert([tmp_path / "live.lcmlog"], tmp_path / "live.rsd.zst")))[0]
    for k in ("action", "state_qpos", "step", "task_id", "stage", "dist_to_go_m"):
        assert np.array_equal(a[k], live[k]), k

    # lcm-logplayer replays a (decompressed) demo log; every message decodes
    plain = tmp_path / "replay.lcmlog"
    plain.write_bytes(zstandard.ZstdDecompressor().decompress(logs[0].read_bytes(), max_output_size=1 << 30))
    n_events = sum(1 for _ in lcmlog.read(str(plain)))
    url2 = bus_url()
    bus = Bus(url2)
    got, bad = [], []

    def on_any(ch, data):
        try:
            channel_type(ch).decode(data)
            got.append(ch)
        except Exception as e:  # noqa: BLE001 - the test counts every failure
            bad.append((ch, e))
    bus.lc.subscribe(".*", on_any).set_queue_capacity(100000)
    player = subprocess.Popen([str(LCM_BIN / "lcm-logplayer"), "-s", "20", "-l", url2, str(plain)])
    t_end = time.time() + 30
    while len(got) + len(bad) < n_events and time.time() < t_end:
        bus.handle(0.05)
    player.wait()
    assert not bad and len(got) == n_events


def test_same_seeds_give_byte_identical_datasets(tmp_path):
    outs = []
    for run in ("x", "y"):
        url = bus_url()
        with sim_daemon(url, "--envs", 2, "--threads", 2 if run == "x" else 1):
            collect(tmp_path / run, url)
        outs.append(convert([tmp_path / run], tmp_path / f"{run}.rsd.zst").read_bytes())
    assert outs[0] == outs[1], "same seeds, other thread count and run: the same bytes"
    ax, _ = dataset.load(str(tmp_path / "x.rsd.zst"))
    assert ax["action"].shape[0] > 100


def test_unknown_task_name_is_an_error(tmp_path):
    with pytest.raises(UserError, match="unknown task 'fly'"):
        collect_demos.main(collect_demos.Args(out=str(tmp_path), tasks="fly"))
