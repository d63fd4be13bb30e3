"""tools/auth.py: signing, verification, replay and key files; the robot bridge, the policy process
and the injector with --auth-key on one bus (a plain or replayed instruction or action is refused).

    cd /work/main && unshare --net sh -c 'ip link set lo up && ip route add 224.0.0.0/4 dev lo && exec "$@"' \
        sh .venv/bin/python -m pytest -q tests/test_auth.py
"""
import collections
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from conftest import ROOT

import auth
from cli import UserError
from simbus import ACTION, INSTRUCTION, OBS, SIM_CMD, Bus, SimClient, channel_type, now_us
from resteer import instruction_t, signed_message_t

ENV = dict(os.environ, PYTHONPATH=f"{ROOT}:{ROOT / 'tools'}:{ROOT / 'build' / 'lcmgen' / 'python'}")
KEY = bytes(range(32))


def key_file(tmp_path, key=KEY, mode=0o600, name="robot.key"):
    p = tmp_path / name
    p.write_bytes(key)
    p.chmod(mode)
    return str(p)


def instruction(text, sim_id="droid"):
    m = instruction_t()
    m.utime, m.sim_id, m.env_id, m.episode_id = now_us(), sim_id, -1, -1
    m.text, m.apply_at_step, m.source = text, -1, instruction_t.OPERATOR
    return m


def resign(m: signed_message_t, key: bytes) -> bytes:
    """A wrapper with its MAC recomputed (what only a key holder can do)."""
    import hashlib
    import hmac
    m.mac = hmac.new(key, auth.mac_input(m.channel, m.sender_id, m.counter, m.payload), hashlib.sha256).digest()
    return m.encode()


# ---------------------------------------------------------------------------- sign / verify
def test_sign_verify_and_channels():
    s, v = auth.Signer(KEY, "policy@gpu:1"), auth.Verifier(KEY, who="t", quiet=True)
    m = s.wrap(ACTION, b"payload")
    assert (m.algorithm, len(m.mac), m.sender_id, m.key_id) == (signed_message_t.HMAC_SHA256, 32, "policy@gpu:1",
                                                                auth.key_id(KEY))
    assert abs(m.counter - now_us()) < 5e6                  # the counter follows the wall clock in us
    assert v.verify("RESTEER_SIGNED_ACTION", m.encode()) == (ACTION, b"payload")
    assert auth.signed_channel(ACTION) == "RESTEER_SIGNED_ACTION" and auth.plain_channel("RESTEER_SIGNED_OBS") == OBS
    assert auth.signed_channel("RESTEER_IMAGE_WRIST") == "RESTEER_SIGNED_IMAGE_WRIST"
    assert all(auth.protected(ch) for ch in (OBS, ACTION, INSTRUCTION, SIM_CMD, "RESTEER_IMAGE_WRIST"))
    assert not auth.protected("RESTEER_SAMPLE_REQUEST")
    # a genuine message moved to another channel, garbage, an unknown algorithm: malformed
    assert v.verify("RESTEER_SIGNED_INSTRUCTION", s.encode(ACTION, b"x")) is None
    assert v.verify("RESTEER_SIGNED_ACTION", b"\x00" * 40) is None
    m = s.wrap(ACTION, b"y")
    m.algorithm = 2
    assert v.verify("RESTEER_SIGNED_ACTION", m.encode()) is None
    assert v.counts == {"malformed": 3} and v.accepted == 1
    assert v.summary() == "1 signed messages accepted, 3 refused (3 malformed)"


def test_replay_is_refused():
    s, v = auth.Signer(KEY, "inject@op:7"), auth.Verifier(KEY, quiet=True)
    first, second = s.encode(INSTRUCTION, b"a"), s.encode(INSTRUCTION, b"b")
    assert v.verify("RESTEER_SIGNED_INSTRUCTION", first) is not None
    assert v.verify("RESTEER_SIGNED_INSTRUCTION", first) is None             # the same message again
    assert v.verify("RESTEER_SIGNED_INSTRUCTION", second) == (INSTRUCTION, b"b")
    assert v.verify("RESTEER_SIGNED_INSTRUCTION", first) is None             # an older one, out of order
    assert v.counts == {"replayed": 2}
    # counters are per sender: another sender's older counter is fine
    other = auth.Signer(KEY, "inject@op:8", clock=lambda: 1000)
    assert v.verify("RESTEER_SIGNED_INSTRUCTION", other.encode(INSTRUCTION, b"c")) is None   # but too old: stale
    assert v.counts["stale"] == 1


def test_bad_mac_and_wrong_key():
    s, v = auth.Signer(KEY, "droid@bot:1"), auth.Verifier(KEY, quiet=True)
    m = s.wrap(OBS, b"observation")
    tampered = bytearray(m.encode())
    tampered[tampered.index(b"observation")] ^= 1                  # one payload bit flipped
    assert v.verify("RESTEER_SIGNED_OBS", bytes(tampered)) is None
    m.counter += 10                                                  # a forged counter (to beat the replay check)
    assert v.verify("RESTEER_SIGNED_OBS", m.encode()) is None
    m.sender_id = "someone else"
    assert v.verify("RESTEER_SIGNED_OBS", m.encode()) is None
    wrong = auth.Signer(b"another key of 32 bytes........!", "intruder")
    assert v.verify("RESTEER_SIGNED_OBS", wrong.encode(OBS, b"observation")) is None
    assert v.counts == {"bad_mac": 4} and v.accepted == 0
    # a refused message does not touch the replay table: the genuine one still goes through
    assert v.verify("RESTEER_SIGNED_OBS", s.encode(OBS, b"observation")) is not None and v.last == {"droid@bot:1": s.counter}


def test_refusals_are_reported_once_then_by_powers_of_ten(capsys):
    v = auth.Verifier(KEY, who="droid")
    for _ in range(12):
        v.unsigned(ACTION)
    v.unsigned(INSTRUCTION)
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 3 and lines[0].startswith("droid: refused RESTEER_ACTION: unsigned message")
    assert "[10 unsigned on RESTEER_ACTION so far]" in lines[1] and "RESTEER_INSTRUCTION" in lines[2]
    assert v.counts["unsigned"] == 13


def test_counter_survives_restarts_and_clock_steps():
    t = {"now": 5_000_000}
    v = auth.Verifier(KEY, quiet=True, clock=lambda: t["now"])
    a = auth.Signer(KEY, "policy", clock=lambda: t["now"])
    msgs = [a.encode(ACTION, b"%d" % i) for i in range(3)]         # same microsecond: counter + 1 each
    assert [signed_message_t.decode(x).counter for x in msgs] == [5_000_000, 5_000_001, 5_000_002]
    assert all(v.verify("RESTEER_SIGNED_ACTION", x) for x in msgs)
    t["now"] = 4_000_000                                             # the clock steps back: still increasing
    assert signed_message_t.decode(a.encode(ACTION, b"x")).counter == 5_000_003
    t["now"] = 9_000_000
    b = auth.Signer(KEY, "policy", clock=lambda: t["now"])          # the same sender restarted: starts at now
    assert v.verify("RESTEER_SIGNED_ACTION", b.encode(ACTION, b"y")) is not None
    assert v.verify("RESTEER_SIGNED_ACTION", msgs[2]) is None and v.counts == {"replayed": 1}
    # a restarted *receiver* has no replay table: the freshness window refuses old recordings
    v2 = auth.Verifier(KEY, quiet=True, clock=lambda: t["now"] + 31_000_000)
    assert v2.verify("RESTEER_SIGNED_ACTION", msgs[0]) is None and v2.counts == {"stale": 1}
    assert v2.verify("RESTEER_SIGNED_ACTION", auth.Signer(KEY, "p", clock=lambda: t["now"] + 30_000_000)
                     .encode(ACTION, b"z")) is not None
    # with the real clock, process ids make sender ids unique
    assert auth.sender_name("inject").startswith("inject@") and auth.sender_name("inject").endswith(f":{os.getpid()}")


def test_key_files(tmp_path):
    assert auth.load_key(key_file(tmp_path)) == KEY
    with pytest.raises(UserError, match="cannot read the key: No such file"):
        auth.load_key(str(tmp_path / "missing.key"))
    with pytest.raises(UserError, match="the key file is empty"):
        auth.load_key(key_file(tmp_path, b"", name="empty.key"))
    with pytest.raises(UserError, match="has 5 bytes, want at least 16"):
        auth.load_key(key_file(tmp_path, b"short", name="short.key"))
    with pytest.raises(UserError, match=r"readable by others \(mode 0644\); run chmod 600"):
        auth.load_key(key_file(tmp_path, mode=0o644, name="open.key"))
    # the tools: one error line, exit 1, before anything moves
    for path, want in (str(tmp_path / "missing.key"), ("no such file", "cannot read the key")), \
            (key_file(tmp_path, b"", name="e"), ("the key file is empty",)):
        r = subprocess.run([sys.executable, str(ROOT / "tools" / "robot_bridge.py"), "--lcm-url", "memq://",
                            "--auth-key", path], env=ENV, capture_output=True, text=True, timeout=30)
        assert r.returncode == 1 and len(r.stderr.splitlines()) == 1 and \
            r.stderr.startswith(f"error: --auth-key {path}: ") and any(w in r.stderr for w in want), r.stderr


def test_unwrap_a_log():
    s = auth.Signer(KEY, "droid")
    obs = s.wrap(OBS, b"o1")
    events = [auth_event(0, "RESTEER_SIGNED_OBS", obs.encode()), auth_event(1, "RESTEER_SAMPLE_REQUEST", b"plain"),
              auth_event(2, "RESTEER_SIGNED_OBS", obs.encode()),                      # a replay in the log
              auth_event(3, "RESTEER_SIGNED_ACTION", resign(s.wrap(ACTION, b"a"), b"x" * 32))]   # another key
    stats = collections.Counter()
    out = list(auth.unwrap(events, KEY, stats))
    assert [(ch, d) for _, ch, d in out] == [(OBS, b"o1"), ("RESTEER_SAMPLE_REQUEST", b"plain")]
    assert stats["refused_replayed"] == 1 and stats["refused_bad_mac"] == 1
    assert len(list(auth.unwrap(events))) == 4                                          # unverified: all


def auth_event(i, ch, data):
    import lcmlog
    return lcmlog.Event(i, now_us(), ch, data)


# ---------------------------------------------------------------------------- on the bus (netns)
def test_auth_bus_signs_and_filters(url):
    tx, rx, plain = auth.AuthBus(url, KEY, "tx"), auth.AuthBus(url, KEY, "rx"), Bus(url)
    rx.verifier.quiet = True
    got, heard_plain, heard_signed = [], [], []
    rx.subscribe(INSTRUCTION, instruction_t, lambda ch, m: got.append((ch, m.text)))
    plain.subscribe(INSTRUCTION, instruction_t, lambda ch, m: heard_plain.append(m.text))
    plain.lc.subscribe("RESTEER_SIGNED_INSTRUCTION", lambda ch, d: heard_signed.append(d))
    tx.publish(INSTRUCTION, instruction("signed"))
    plain.publish(INSTRUCTION, instruction("plain"))
    t_end = time.time() + 2
    while time.time() < t_end and not (got and heard_plain and heard_signed and rx.verifier.counts["unsigned"]):
        for b in (rx, plain):
            b.handle(0.02)
    assert got == [(INSTRUCTION, "signed")] and heard_plain == ["plain"] and len(heard_signed) == 1
    assert rx.verifier.counts == {"unsigned": 1}
    assert channel_type("RESTEER_SIGNED_INSTRUCTION") is signed_message_t
    # a key holder's message that is not an instruction_t: verified, then counted as undecodable
    tx.lc.publish("RESTEER_SIGNED_INSTRUCTION", tx.signer.encode(INSTRUCTION, b"not an instruction"))
    t_end = time.time() + 2
    while time.time() < t_end and not rx.decode_errors:
        rx.handle(0.02)
    assert rx.decode_errors == 1 and got == [(INSTRUCTION, "signed")] and rx.verifier.accepted == 2


@pytest.fixture
def setup(url, tmp_path):
    return url, key_file(tmp_path)


def test_bridge_refuses_unsigned_and_replayed_and_the_keyed_policy_drives_it(setup):
    """Acceptance: with --auth-key the bridge refuses plain and replayed instructions and actions (and
    counts them), and a policy process and an injector with the same key drive and steer it."""
    from test_openpi import FakeOpenpi, policy
    from test_robot_bridge import at_step, bridge, chunk
    url, keyf = setup
    t0 = time.monotonic()
    with FakeOpenpi() as srv, bridge(url, "--instruction", "close the oven", "--auth-key", keyf, "--republish-s", 0.3,
                                     "--cameras", "exterior_1_left=1,wrist=2") as (proc, err):
        c = SimClient(auth.AuthBus(url, KEY, "test"), "droid")      # the operator, with the key
        plain = SimClient(Bus(url), "droid")                          # anyone on the LAN, without it
        heard_plain = []
        plain.bus.lc.subscribe(OBS, lambda ch, d: heard_plain.append(d))
        assert c.wait_info().sim_id == "droid"
        o = at_step(c, 0)
        ep, a = o.episode_id, np.zeros((15, 8))
        a[:, 0] = 0.1

        def settle(s=0.5):
            t_end = time.time() + s
            while time.time() < t_end:
                c.bus.handle(0.02)
                plain.bus.handle(0.0)

        # 1. plain (unsigned) action, instruction and shutdown: refused and counted, nothing moves
        plain.bus.publish(ACTION, chunk(a, n_execute=2, episode=ep))
        plain.instruct("put the white bowl in the sink")
        plain.shutdown()
        # 2. signed with another key, and a genuine chunk with one bit flipped: bad MAC
        auth.AuthBus(url, os.urandom(32), "intruder").publish(ACTION, chunk(a, n_execute=2, episode=ep))
        forged = bytearray(auth.Signer(KEY, "test-forge").encode(ACTION, chunk(a, n_execute=2, episode=ep).encode()))
        forged[-60] ^= 1                     # in the payload (after it: key id 21 bytes, algorithm 1, MAC 32)
        c.bus.lc.publish("RESTEER_SIGNED_ACTION", bytes(forged))
        settle()
        assert c.obs[0].step == 0 and c.obs[0].instruction == "close the oven" and proc.poll() is None
        assert heard_plain == []                                      # the bridge publishes signed messages only
        lines = err().splitlines()
        for ch in (ACTION, INSTRUCTION, SIM_CMD):
            assert any(x.startswith(f"droid: refused {ch}: unsigned message") for x in lines), lines
        assert any("bad MAC from 'intruder@" in x and "another key" in x for x in lines)
        assert sum("bad MAC" in x for x in lines) == 1                # one line per kind and channel (then 10th, ...)

        # 3. a signed instruction is applied; replayed later, it is refused
        signer = auth.Signer(KEY, "test-replay")
        sink = signer.encode(INSTRUCTION, instruction("put the white bowl in the sink").encode())
        c.bus.lc.publish("RESTEER_SIGNED_INSTRUCTION", sink)
        c.wait(lambda: c.obs[0].instruction == "put the white bowl in the sink", "the signed switch", 3)
        c.instruct("close the oven")
        c.wait(lambda: c.obs[0].instruction == "close the oven" and c.obs[0].instruction_step == 0, "switch back", 3)
        c.bus.lc.publish("RESTEER_SIGNED_INSTRUCTION", sink)          # the recorded message again
        # 4. a signed chunk moves the arm two steps; the same bytes again are refused as a replay
        go = signer.encode(ACTION, chunk(a, n_execute=2, episode=ep).encode())
        c.bus.lc.publish("RESTEER_SIGNED_ACTION", go)
        o2 = at_step(c, 2, 3)
        assert np.allclose(np.asarray(o2.joint_pos) - o.joint_pos, [2 * 0.1 * 0.2, 0, 0, 0, 0, 0, 0], atol=1e-5)
        c.bus.lc.publish("RESTEER_SIGNED_ACTION", go)
        settle()
        assert c.obs[0].step == 2 and c.obs[0].instruction == "close the oven"
        assert sum("replayed message from 'test-replay'" in x for x in err().splitlines()) == 2
        c.wait(lambda: c.info.rejected_messages == 7, "the refusals in the heartbeat", 3)   # 3 + 2 + 2

        # 5. the policy process with the key drives the bridge (signed frames, observations, chunks)
        with policy(url, srv.port, "--openpi-map", "droid", "--auth-key", keyf, "--policy-id", "pol") as pol:
            c.wait(lambda: c.obs[0].step >= 10, "the keyed policy's chunk", 10)
            assert srv.requests and srv.requests[0]["prompt"] == "close the oven" and pol.errors() == []
            # 6. the injector with the key steers it; without the key it sees no robot
            r = subprocess.run([sys.executable, str(ROOT / "tools" / "inject.py"), "--lcm-url", url, "--sim-id",
                                "droid", "--auth-key", keyf, "--confirm-s", "2", "put the white bowl in the sink"],
                               env=ENV, capture_output=True, text=True, timeout=30)
            assert r.returncode == 0 and json.loads(r.stdout.splitlines()[0])["instruction"] == \
                "put the white bowl in the sink", r.stderr
            c.wait(lambda: c.obs[0].instruction == "put the white bowl in the sink", "the injected switch", 3)
            r = subprocess.run([sys.executable, str(ROOT / "tools" / "inject.py"), "--lcm-url", url, "--sim-id",
                                "droid", "--wait-s", "1.5", "close the oven"],
                               env=ENV, capture_output=True, text=True, timeout=30)
            assert r.returncode == 1 and "only signed heartbeats were heard: pass --auth-key" in r.stderr
            c.wait(lambda: c.obs[0].instruction_step > 2 and c.obs[0].step > c.obs[0].instruction_step,
                   "the policy to follow the new instruction", 10)
            assert "refused" not in pol.text()
        proc.send_signal(signal.SIGTERM)
        proc.wait(10)
        summary = err().splitlines()
        summary = [x for x in summary if " steps, " in x][-1]
        assert summary.endswith("refused (3 unsigned, 2 bad MAC, 2 replayed)"), summary
    assert time.monotonic() - t0 < 40
