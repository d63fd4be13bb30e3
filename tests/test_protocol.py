"""The switch protocol, real-time mode, cameras and several sims on one bus."""
import re
import signal
import time
import xml.etree.ElementTree as ET

import numpy as np
from conftest import ROOT, TASKS, bus_url, client, sim_daemon

from resteer import event_t

ZERO10 = np.zeros((10, 7))


def test_switch_applies_exactly_at_step_and_drops_the_queue(url):
    with sim_daemon(url):
        sim = client(url)
        o = sim.reset(0, seed=4, instruction=TASKS[3], step_limit=100)
        sim.instruct(TASKS[7], env=0, apply_at_step=7, episode_id=o.episode_id)
        sim.send_chunk(o, ZERO10, 10)          # would run to step 10 without the switch
        seen = {}
        sim.wait(lambda: (n := sim.obs.get(0)) and n.step == 7 and n.queued_actions == 0
                 and seen.setdefault("o", n), "step 7", 5)
        time.sleep(0.3)
        sim.bus.handle(0.1)
        at7 = sim.obs[0]
        assert at7.step == 7, "the env must wait at the switch step for a new chunk"
        assert at7.instruction == TASKS[7] and at7.task_index == 7 and at7.instruction_step == 7
        assert at7.queued_actions == 0
        # a late chunk computed for the old instruction is ignored
        stale = type(at7).decode(at7.encode())
        stale.instruction = TASKS[3]
        sim.send_chunk(stale, ZERO10, 5)
        time.sleep(0.3)
        sim.bus.handle(0.1)
        assert sim.obs[0].step == 7
        n = sim.act(at7, ZERO10, 5)
        assert n.step == 12 and n.instruction == TASKS[7]
        applied = [e for e in sim.events if e.type == event_t.INSTRUCTION_APPLIED]
        assert [e.step for e in applied] == [7]
        # "now": the current step is re-published under the new instruction
        sim.instruct(TASKS[0], env=0)
        now = sim.wait(lambda: (m := sim.obs.get(0)) and m.instruction == TASKS[0] and m, "now", 5)
        assert now.step == 12 and now.instruction_step == 12


def test_episode_end_event_reports_success_steps(url):
    with sim_daemon(url):
        sim = client(url)
        o = sim.reset(0, seed=4, instruction=TASKS[3], step_limit=10)
        o = sim.act(o, ZERO10, 10)
        assert o.episode_over and o.step == 10
        end = sim.wait(lambda: [e for e in sim.events if e.type == event_t.EPISODE_END], "end", 5)[0]
        assert end.end_reason == event_t.END_STEP_LIMIT and not end.success
        assert end.n_tasks == 10 and list(end.first_success_step) == [-1] * 10


def test_realtime_mode_holds_still_and_reports_a_stall(url):
    with sim_daemon(url, "--realtime-hz", 40):
        sim = client(url)
        o = sim.reset(0, seed=4, instruction=TASKS[3], step_limit=1000)
        time.sleep(0.5)
        later = sim.wait(lambda: (m := sim.obs.get(0)) and m.step >= 10 and m, "steps", 5)
        stalls = [e for e in sim.events if e.type == event_t.STALL]
        assert len(stalls) == 1, "one event at the onset of a stall"
        assert np.linalg.norm(np.array(later.eef_pos) - np.array(o.eef_pos)) < 0.01
        sim.send_chunk(later, ZERO10, 10)


def test_cameras_publish_jpeg(url):
    from resteer import image_t
    with sim_daemon(url, "--cameras", "agentview,wrist", "--camera-hz", 20, "--camera-size", 64):
        sim = client(url)
        got = {}
        for cam in ("AGENTVIEW", "WRIST"):
            sim.bus.subscribe("RESTEER_IMAGE_" + cam, image_t, lambda ch, m: got.setdefault(m.camera, m))
        o = sim.reset(0, seed=4, instruction=TASKS[3])
        sim.act(o, ZERO10, 2)
        sim.wait(lambda: len(got) == 2, "two cameras", 10)
    for m in got.values():
        assert m.encoding == image_t.JPEG and m.width == m.height == 64
        assert bytes(m.data[:2]) == b"\xff\xd8" and m.size == len(m.data) > 500


def test_two_sims_share_a_bus(url):
    with sim_daemon(url, sim_id="a"), sim_daemon(url, sim_id="b"):
        a, b = client(url, "a"), client(url, "b")
        oa = a.reset(0, seed=1, instruction=TASKS[3])
        ob = b.reset(0, seed=2, instruction=TASKS[3])
        assert oa.sim_id == "a" and ob.sim_id == "b"
        a.act(oa, ZERO10, 5)
        time.sleep(0.2)
        b.bus.handle(0.05)
        assert b.obs[0].step == 0, "actions for sim a must not move sim b"


def test_scene_grasps_by_friction_only():
    root = ET.parse(ROOT / "sim" / "scenes" / "libero_goal.xml").getroot()
    assert root.findall(".//equality/weld") == [], "no welds"
    assert root.findall(".//equality/connect") == []
    bodies = {b.get("name"): b for b in root.iter("body")}
    for obj in ("bowl", "plate", "cream_cheese", "wine_bottle"):
        assert bodies[obj].find("freejoint") is not None, f"{obj} must be a free body"
        assert bodies[obj].get("mocap") != "true"


def test_realtime_late_chunk_runs_from_the_current_step(url):
    """Real time does not wait for the policy: a chunk answering step s that arrives at step t > s
    runs from its action t - s; a chunk whose executed part is all in the past is dropped."""
    with sim_daemon(url, "--realtime-hz", 20):
        sim = client(url)
        o = sim.reset(0, seed=4, instruction=TASKS[3], step_limit=1000)
        o = sim.wait(lambda: (m := sim.obs.get(0)) and m.step >= 2 and m, "step 2", 5)
        chunk = np.zeros((10, 7))
        chunk[:, 0] = 0.05 * (np.arange(10) + 1)    # action i moves x by 0.05 (i + 1): its index is visible
        chunk[:, 6] = -1
        sim.wait(lambda: sim.obs[0].step >= o.step + 3, "three steps later", 5)
        sim.send_chunk(o, chunk, 10)
        seen = []
        t_end = time.time() + 2.0
        while time.time() < t_end:
            sim.bus.handle(0.05)
            m = sim.obs[0]
            if m.last_action[0] != 0 and (not seen or seen[-1].step != m.step):
                seen.append(m)
        assert len(seen) >= 3
        idx = [int(round(m.last_action[0] / 0.05)) - 1 for m in seen]
        assert idx == [m.step - 1 - o.step for m in seen]       # action for step t is index t - s
        assert idx[0] >= 3 and idx[-1] == 9                     # the elapsed ones were skipped
        old = sim.obs[0]
        sim.wait(lambda: sim.obs[0].step >= old.step + 3, "three more steps", 5)
        sim.send_chunk(old, chunk, 2)                           # both actions already past: dropped
        time.sleep(0.5)
        sim.bus.handle(0.1)
        assert sim.obs[0].last_action[0] == 0


def test_sigterm_exits_cleanly_with_the_physics_cpu_line(url):
    with sim_daemon(url, "--threads", "2") as d:
        sim = client(url)
        o = sim.reset(0, seed=4, instruction=TASKS[3], step_limit=100)   # + 10 warm-up steps
        o = sim.act(o, ZERO10, 10)
        assert o.step == 10
        d.proc.send_signal(signal.SIGTERM)
        assert d.proc.wait(timeout=5) == 0
        last = d.stderr_lines()[-1]
        m = re.search(r"exit: control_steps (\d+) physics_cpu_s ([\d.]+)", last)
        assert m, last
        assert int(m.group(1)) == 20 and float(m.group(2)) > 0


def test_cpp_channel_names_come_from_sim_channels_h_and_match_simbus():
    """sim/channels.h is the C++ side's one list of channel names: it equals tools/simbus.py's
    constants, and no other C++ source spells a RESTEER_ channel literal."""
    import simbus
    header = (ROOT / "sim" / "channels.h").read_text()
    cpp = dict(re.findall(r'constexpr\s+const\s+char\s*\*\s*(\w+)\s*=\s*"([^"]*)"\s*;', header))
    names = ("OBS", "ACTION", "INSTRUCTION", "INSTRUCTION2", "SIM_CMD", "SIM_INFO", "EVENT", "SAMPLE_REQUEST",
             "SAMPLE_REPLY", "IMAGE_PREFIX")
    assert cpp == {n: getattr(simbus, n) for n in names}
    sources = [*ROOT.glob("sim/*.cc"), *ROOT.glob("sim/*.h"), ROOT / "bench" / "zero_client.cc"]
    literal = {str(p.relative_to(ROOT)): re.findall(r'"RESTEER_\w*"', p.read_text())
               for p in sources if p.name != "channels.h"}
    assert not any(literal.values()), {k: v for k, v in literal.items() if v}
