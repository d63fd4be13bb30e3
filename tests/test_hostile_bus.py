"""A sim, a policy process and an evaluation keep running through a flood of hostile traffic on
every channel (>= 20,000 byte-level messages, >= 3,000 well-formed hostile ones), with bounded
memory, and the evaluation's summary is identical to the same grid run without the flood."""
import itertools
import json
import os
import random
import subprocess
import sys
import threading
import time
from pathlib import Path

from conftest import ROOT, TASKS, bus_url, sim_daemon
from hostile import byte_level, well_formed

from simbus import (ACTION, EVENT, IMAGE_PREFIX, INSTRUCTION, INSTRUCTION2, OBS, SAMPLE_REPLY, SAMPLE_REQUEST,
                    SIM_CMD, SIM_INFO, Bus)

N_BYTE_LEVEL, N_WELL_FORMED = 20_000, 3_000
RATE_PER_S = 2000          # hostile messages per second at least (a flood, but below what drops real packets)
MAX_RATE_PER_S = 8000      # at most: a fast machine's evaluation is short, so the flood is sped up to fit in it
GRID = ["--sources", "3,9", "--targets", "3,9", "--switch-steps", "0:60:20", "--repeats", "3",
        "--discover-s", "1.5", "--sims", "fuzz-target"]
CHANNELS = [OBS, ACTION, INSTRUCTION, INSTRUCTION2, SIM_CMD, SIM_INFO, EVENT, SAMPLE_REQUEST, SAMPLE_REPLY,
            IMAGE_PREFIX + "AGENTVIEW", "RESTEER_SIGNED", "SOMEONE_ELSES_CHANNEL"]


def hwm_kb(pid: int) -> int:
    """The process's resident-set high-water mark (VmHWM): its exact peak so far, not a sample."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1])
    raise AssertionError(f"no VmHWM for pid {pid}")


def evaluate(url, out):
    """Run the evaluator as its own process; returns (summary without paths, peak RSS kB, stderr).
    The peak is the kernel's ru_maxrss of the reaped child (exact, whatever the machine's load)."""
    p = subprocess.Popen([sys.executable, str(ROOT / "tools" / "evaluate.py"), "--out", str(out),
                          "--lcm-url", url, *GRID], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    err = []
    reader = threading.Thread(target=lambda: err.append(p.stderr.read()), daemon=True)
    reader.start()
    deadline = time.monotonic() + 240
    while True:
        pid, status, usage = os.wait4(p.pid, os.WNOHANG)
        if pid:
            break
        if time.monotonic() > deadline:
            p.kill()
            os.wait4(p.pid, 0)
            reader.join(5)
            raise AssertionError("evaluation hung: " + "".join(err)[-3000:])
        time.sleep(0.05)
    p.returncode = os.waitstatus_to_exitcode(status)
    reader.join(5)
    err = "".join(err)
    assert p.returncode == 0, err[-2000:]
    s = json.loads((out / "summary.json").read_text())
    return s, usage.ru_maxrss, err


def test_hostile_flood_changes_nothing(tmp_path):
    url = bus_url()
    with sim_daemon(url, "--envs", 4, sim_id="fuzz-target") as sim:
        pol = subprocess.Popen([sys.executable, str(ROOT / "tools" / "serve_policy.py"), "--lcm-url", url,
                                "--checkpoint", str(ROOT / "ckpt" / "base" / "policy")],
                               stderr=(tmp_path / "policy.stderr").open("w"))
        try:
            # the reference run (it also warms both processes up); its real traffic, to truncate
            bus, real = Bus(url), []
            subs = [bus.lc.subscribe(ch, lambda c, d: len(d) > 8 and len(real) < 200 and real.append(d))
                    for ch in (OBS, EVENT, SIM_INFO, ACTION)]
            cap = threading.Event()
            t = threading.Thread(target=lambda: [bus.lc.handle_timeout(50) for _ in iter(cap.is_set, True)])
            t.start()
            t_ref = time.monotonic()
            reference, ref_rss, _ = evaluate(url, tmp_path / "ref")
            ref_s = time.monotonic() - t_ref
            # the whole flood must fit well inside the evaluation (which is no faster under the flood)
            rate = max(RATE_PER_S, 1.5 * (N_BYTE_LEVEL + N_WELL_FORMED) / ref_s)
            assert rate <= MAX_RATE_PER_S, f"the reference evaluation took {ref_s:.1f} s: too short for the flood"
            cap.set()
            t.join()
            for sub in subs:
                bus.lc.unsubscribe(sub)
            assert reference["num_rollouts"] == 36 and len(real) == 200
            base = {p: hwm_kb(p) for p in (sim.proc.pid, pol.pid)}
            sent = {"bytes": 0, "well_formed": 0}
            done = threading.Event()

            def flood():
                rng = random.Random(20)
                gens = {"bytes": byte_level(CHANNELS, real, rng),
                        "well_formed": well_formed("fuzz-target", 4, TASKS, CHANNELS, rng)}
                t0 = time.monotonic()
                for n in itertools.count():
                    if done.is_set():
                        return
                    kind = "well_formed" if n % 7 == 0 else "bytes"
                    ch, data = next(gens[kind])
                    bus.lc.publish(ch, data)
                    sent[kind] += 1
                    if n % 50 == 0:
                        time.sleep(max(0.0, t0 + n / rate - time.monotonic()))

            f = threading.Thread(target=flood, daemon=True)
            f.start()
            fuzzed, fuzz_rss, err = evaluate(url, tmp_path / "fuzzed")
            done.set()
            f.join(5)
            assert sent["bytes"] >= N_BYTE_LEVEL and sent["well_formed"] >= N_WELL_FORMED, (
                f"the evaluation ended before the flood was sent: {sent}")
            assert sim.proc.poll() is None, "sim died: " + "\n".join(sim.stderr_lines()[-5:])
            assert pol.poll() is None, "policy process died"
            assert fuzzed == reference
            # peaks past what the same processes reached without the flood (high-water marks: exact)
            for pid, name in ((sim.proc.pid, "sim"), (pol.pid, "policy")):
                growth_mb = (hwm_kb(pid) - base[pid]) / 1024
                assert growth_mb < 20, f"{name} grew {growth_mb:.1f} MB"
            assert (fuzz_rss - ref_rss) / 1024 < 20, f"evaluator peak {ref_rss} kB -> {fuzz_rss} kB"
            # the refusals were counted, not hidden
            assert any("rejected" in ln for ln in sim.stderr_lines())
        finally:
            pol.terminate()
            try:
                pol.wait(timeout=10)
            except subprocess.TimeoutExpired:
                pol.kill()
                pol.wait()
