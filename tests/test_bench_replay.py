"""resteer-sim --bench-replay: logged control steps replayed on their own states, and
bench/physics_replay's variant table on the same log."""
import subprocess

import numpy as np
import pytest
from conftest import SIM, TASKS, bus_url, client, sim_daemon
from test_determinism import actions_for

import lcmlog

from bench import physics_replay

STEPS = 30


def replay(log, *extra):
    r = subprocess.run([str(SIM), "--lcm-url", "memq://", "--bench-replay", str(log), "--bench-repeats", "1",
                        *extra], capture_output=True, text=True)
    return r, dict(line.split() for line in r.stdout.splitlines())


@pytest.fixture(scope="module")
def episode_log(tmp_path_factory):
    """A logged episode: reset, STEPS steps of varied actions with grip changes, every observation."""
    url = bus_url()
    raw = []
    with sim_daemon(url):
        sim = client(url)
        sim.bus.lc.subscribe("RESTEER_OBS", lambda ch, data: raw.append((0, ch, data)))
        o = sim.reset(0, seed=11, instruction=TASKS[0], step_limit=200)
        while o.step < STEPS:
            o = sim.act(o, actions_for(o.step))
    path = tmp_path_factory.mktemp("replay") / "episode.lcmlog"
    lcmlog.write(str(path), raw)
    return path, raw


def test_every_logged_step_reproduces_bit_for_bit(episode_log):
    path, _ = episode_log
    r, out = replay(path)
    assert r.returncode == 0, r.stderr
    assert int(out["pairs"]) == STEPS            # steps 0 -> 1, ..., STEPS - 1 -> STEPS
    assert int(out["pairs_reproduced_exactly"]) == STEPS
    assert float(out["max_abs_dqpos_vs_log"]) == 0.0
    assert int(out["raw_mismatch_pairs"]) == 0   # bare mj_step with the recorded controls: same states
    assert 0 < float(out["raw_us_per_control_step"]) < float(out["full_us_per_control_step"])
    stages = sum(float(v) for k, v in out.items() if k.startswith("stage_") and k != "stage_other_fraction")
    assert 0.5 < stages <= 1.0


def test_truncated_log_replays_the_complete_events(episode_log, tmp_path):
    path, _ = episode_log
    data = path.read_bytes()
    cut = tmp_path / "cut.lcmlog"
    cut.write_bytes(data[: len(data) * 2 // 3])
    r, out = replay(cut)
    assert r.returncode == 0, r.stderr
    assert 0 < int(out["pairs"]) < STEPS
    assert int(out["pairs_reproduced_exactly"]) == int(out["pairs"])


def test_logs_without_pairs_are_one_error_line(episode_log, tmp_path):
    path, raw = episode_log
    junk = tmp_path / "junk.lcmlog"
    junk.write_bytes(b"not an lcm log at all" * 10)
    one = tmp_path / "one.lcmlog"
    lcmlog.write(str(one), raw[:1] + [(0, "RESTEER_OBS", b"\x00" * 40)])   # one observation, one torn message
    for p in (junk, one, tmp_path / "missing.lcmlog"):
        r, _ = replay(p)
        lines = r.stderr.strip().splitlines()
        assert r.returncode != 0 and lines[-1].startswith("error: --bench-replay"), r.stderr
    r, _ = replay(one)
    assert "skipped 1 undecodable" in r.stderr


def test_variant_table_on_a_fixed_log(episode_log, tmp_path):
    path, _ = episode_log
    res = physics_replay.main(physics_replay.Args(log=str(path), out=str(tmp_path), rounds=1, repeats=1,
                                                  variants="baseline,tolerance_1e-5"))
    base, tol = res["variants"]["baseline"], res["variants"]["tolerance_1e-5"]
    assert res["pairs"] == STEPS and base["ratio_to_reference"] == 1.0
    assert base["max_abs_dqpos_vs_log"] == 0.0 and tol["max_abs_dqpos_vs_log"] < 1e-3  # free motion: ~no change
    assert (tmp_path / "physics_replay.json").exists()
    with pytest.raises(SystemExit, match="unknown variant"):
        physics_replay.main(physics_replay.Args(log=str(path), out=str(tmp_path), variants="baseline,fast"))
    assert np.isfinite(tol["full_us_per_control_step"])
