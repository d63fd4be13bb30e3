"""Message authentication for the robot path (docs/deploy.md, "Threat model and authentication").

    head -c 32 /dev/urandom > robot.key && chmod 600 robot.key      # copy it to every robot-path machine
    python tools/robot_bridge.py --auth-key robot.key ...            # and serve_policy.py / inject.py
    .venv/bin/python tools/auth.py runs/droid.lcmlog --out runs/droid-plain.lcmlog --auth-key robot.key

LCM has no authentication: anyone who can send to the multicast group can publish on any channel.
With a key, a process publishes each robot-path message (channels OBS, IMAGE_*, ACTION,
INSTRUCTION, SIM_CMD, SIM_INFO, EVENT) as a signed_message_t on RESTEER_SIGNED_<X> instead of
RESTEER_<X>: HMAC-SHA256 over (channel, sender id, counter, payload) with the shared key. A
receiver with the key accepts a robot-path message only from the signed channel, and only if its
MAC verifies, its inner channel is the one it arrived on, its counter is greater than the last one
accepted from that sender (replay) and not older than MAX_AGE_S by the receiver's clock (a replay
after the receiver restarted). Plain messages on the robot-path channels it consumes are refused.
Every refusal is counted by kind (unsigned, bad MAC, replayed, stale, malformed); the first of
each kind and channel, then the 10th, 100th, ..., print one stderr line.

Run as a program, it unwraps a log recorded with keys: every RESTEER_SIGNED_<X> event becomes its
inner message on RESTEER_<X> (verified with --auth-key, refused ones dropped; unverified without),
so tools/log_to_dataset.py, tools/render_episode.py and lcm-logplayer read it like any log.
"""
from __future__ import annotations

import collections
import hashlib
import hmac
import os
import socket
import stat
import struct
import sys
from dataclasses import dataclass, field

from cli import UserError
from simbus import ACTION, EVENT, IMAGE_PREFIX, INSTRUCTION, OBS, SIM_CMD, SIM_INFO, Bus, decode, now_us

from resteer import signed_message_t

SIGNED_PREFIX = "RESTEER_SIGNED_"
ROBOT_PATH = (OBS, ACTION, INSTRUCTION, SIM_CMD, SIM_INFO, EVENT)   # plus every IMAGE_PREFIX channel
MAX_AGE_S = 30.0          # refuse a signed message whose counter is older than this by our clock
MIN_KEY_BYTES = 16
_TAG = b"resteer-signed-v1\x00"
KINDS = ("unsigned", "bad_mac", "replayed", "stale", "malformed")
_KIND_TEXT = {"bad_mac": "bad MAC"}


def protected(channel: str) -> bool:
    """Whether a channel is on the robot path (signed when a key is set)."""
    return channel in ROBOT_PATH or channel.startswith(IMAGE_PREFIX)


def signed_channel(channel: str) -> str:
    """RESTEER_ACTION -> RESTEER_SIGNED_ACTION."""
    assert channel.startswith("RESTEER_") and not channel.startswith(SIGNED_PREFIX), channel
    return SIGNED_PREFIX + channel[len("RESTEER_"):]


def plain_channel(channel: str) -> str | None:
    """RESTEER_SIGNED_ACTION -> RESTEER_ACTION; None for a channel that is not a signed one."""
    return "RESTEER_" + channel[len(SIGNED_PREFIX):] if channel.startswith(SIGNED_PREFIX) else None


def load_key(path: str) -> bytes:
    """The key in file `path` (raw bytes, >= 16); refuses a missing, empty, short or non-private file."""
    how = "make one with: head -c 32 /dev/urandom > robot.key && chmod 600 robot.key"
    try:
        st = os.stat(path)
        with open(path, "rb") as f:
            key = f.read()
    except OSError as e:
        raise UserError(f"--auth-key {path}: cannot read the key: {e.strerror} ({how})") from None
    if not stat.S_ISREG(st.st_mode):
        raise UserError(f"--auth-key {path}: not a regular file")
    if not key:
        raise UserError(f"--auth-key {path}: the key file is empty ({how})")
    if len(key) < MIN_KEY_BYTES:
        raise UserError(f"--auth-key {path}: the key has {len(key)} bytes, want at least {MIN_KEY_BYTES} "
                        f"random bytes ({how})")
    if st.st_mode & 0o077:
        raise UserError(f"--auth-key {path}: readable by others (mode {stat.S_IMODE(st.st_mode):04o}); "
                        f"run chmod 600 {path}")
    return key


def key_id(key: bytes) -> str:
    """A short public name of a key (16 hex digits), to tell a wrong key from a tampered message."""
    return hashlib.sha256(b"resteer key id" + key).hexdigest()[:16]


def mac_input(channel: str, sender_id: str, counter: int, payload: bytes) -> bytes:
    c, s = channel.encode(), sender_id.encode()
    return b"".join([_TAG, struct.pack(">I", len(c)), c, struct.pack(">I", len(s)), s,
                     struct.pack(">qI", counter, len(payload)), payload])


def _printable(text: str, n: int = 64) -> str:
    """Unauthenticated text for a stderr line: at most n characters, anything but printable ASCII escaped."""
    return "".join(c if c.isascii() and c.isprintable() else repr(c)[1:-1] if c.isascii() else f"\\u{ord(c):04x}"
                   for c in text[:n]) + ("..." if len(text) > n else "")


def sender_name(name: str) -> str:
    """A sender id unique per running process: NAME@HOST:PID."""
    return f"{name}@{socket.gethostname()}:{os.getpid()}"


class Signer:
    """Wraps encoded messages in signed_message_t. The counter follows the wall clock in us and
    always grows (max(now, previous + 1)), so a restarted sender never goes backwards."""

    def __init__(self, key: bytes, sender_id: str, clock=now_us):
        self.key, self.sender_id, self.clock, self.counter = key, sender_id, clock, 0
        self.key_id = key_id(key)

    def wrap(self, channel: str, payload: bytes) -> signed_message_t:
        self.counter = max(self.clock(), self.counter + 1)
        m = signed_message_t()
        m.utime, m.channel, m.sender_id, m.counter = now_us(), channel, self.sender_id, self.counter
        m.payload_size, m.payload = len(payload), bytes(payload)
        m.key_id, m.algorithm = self.key_id, signed_message_t.HMAC_SHA256
        m.mac = hmac.new(self.key, mac_input(channel, self.sender_id, m.counter, m.payload), hashlib.sha256).digest()
        return m

    def encode(self, channel: str, payload: bytes) -> bytes:
        return self.wrap(channel, payload).encode()


@dataclass
class Verifier:
    """Checks signed messages; keeps the last counter per sender; counts and reports refusals."""
    key: bytes
    who: str = "auth"                       # prefix of the stderr lines
    max_age_s: float = MAX_AGE_S
    clock: object = now_us
    quiet: bool = False
    last: dict = field(default_factory=dict)                        # sender_id -> last accepted counter
    counts: collections.Counter = field(default_factory=collections.Counter)        # kind -> refusals
    by_channel: collections.Counter = field(default_factory=collections.Counter)   # (kind, channel) -> refusals
    accepted: int = 0

    def __post_init__(self):
        self.key_id = key_id(self.key)

    @property
    def refused(self) -> int:
        return sum(self.counts.values())

    def refuse(self, kind: str, channel: str, why: str) -> None:
        self.counts[kind] += 1
        self.by_channel[kind, channel] += 1
        n = self.by_channel[kind, channel]
        if not self.quiet and (n in (1, 10, 100, 1000, 10000, 100000) or n % 1000000 == 0):
            print(f"{self.who}: refused {channel}: {why} [{n} {_KIND_TEXT.get(kind, kind)} on {channel} so far]",
                  file=sys.stderr, flush=True)

    def unsigned(self, channel: str) -> None:
        self.refuse("unsigned", channel, f"unsigned message (with --auth-key only {signed_channel(channel)} "
                                         "messages signed with the same key are accepted)")

    def verify(self, outer: str, data: bytes):
        """(inner channel, payload bytes) of a signed message that arrived on channel `outer`, or None
        (refused and counted)."""
        inner = plain_channel(outer) or outer
        try:
            m = signed_message_t.decode(data)
        except Exception as e:   # not a signed_message_t, truncated
            return self.refuse("malformed", inner, f"cannot decode {len(data)} bytes as signed_message_t: {e}")
        if m.algorithm != signed_message_t.HMAC_SHA256:
            return self.refuse("malformed", inner, f"unknown algorithm {m.algorithm} (want HMAC_SHA256 = 1)")
        want = hmac.new(self.key, mac_input(m.channel, m.sender_id, m.counter, m.payload), hashlib.sha256).digest()
        if not hmac.compare_digest(want, m.mac):
            who = _printable(m.sender_id)   # not authenticated: anyone's text, kept short and printable
            why = (f"bad MAC from '{who}': signed with another key (key id {_printable(m.key_id)}, ours {self.key_id})"
                   if m.key_id != self.key_id else f"bad MAC from '{who}': the message was altered")
            return self.refuse("bad_mac", inner, why)
        if m.channel != inner:   # a genuine message moved to another channel
            return self.refuse("malformed", inner, f"signed for channel {m.channel}, arrived on {outer}")
        last = self.last.get(m.sender_id)
        if last is not None and m.counter <= last:
            return self.refuse("replayed", inner, f"replayed message from '{m.sender_id}' (counter {m.counter}, "
                                                  f"last accepted {last})")
        now = self.clock()
        if now - m.counter > self.max_age_s * 1e6:
            return self.refuse("stale", inner, f"old message from '{m.sender_id}': counter {(now - m.counter) / 1e6:.1f} s "
                                               f"older than this host's clock (max {self.max_age_s:g} s): replayed, "
                                               "or the hosts' clocks differ (sync them, e.g. NTP)")
        self.last[m.sender_id] = m.counter
        self.accepted += 1
        if len(self.last) > 256:   # forget senders silent for max_age_s: their old messages are stale anyway
            self.last = {s: c for s, c in self.last.items() if now - c <= self.max_age_s * 1e6}
        return m.channel, m.payload

    def summary(self) -> str:
        parts = [f"{self.counts[k]} {_KIND_TEXT.get(k, k)}" for k in KINDS if self.counts[k]]
        return f"{self.accepted} signed messages accepted, {self.refused} refused" + \
            (f" ({', '.join(parts)})" if parts else "")


class AuthBus(Bus):
    """A Bus that signs what it publishes on robot-path channels (on RESTEER_SIGNED_<X>) and accepts
    only signed, fresh, verified messages on the robot-path channels it subscribes to (counting the
    plain ones it hears there). Other channels pass through as on a plain Bus."""

    def __init__(self, url: str, key: bytes, name: str, max_age_s: float = MAX_AGE_S):
        super().__init__(url)
        self.signer = Signer(key, sender_name(name))
        self.verifier = Verifier(key, who=name, max_age_s=max_age_s)
        self._plain_watch: set = set()

    def publish(self, channel: str, msg) -> None:
        if not protected(channel):
            return super().publish(channel, msg)
        self.lc.publish(signed_channel(channel), self.signer.encode(channel, msg.encode()))

    def _watch_plain(self, channel: str) -> None:
        """Count (and refuse) the plain messages on a robot-path channel we consume."""
        if channel not in self._plain_watch:
            self._plain_watch.add(channel)
            self.lc.subscribe(channel, lambda ch, data: self.verifier.unsigned(ch)).set_queue_capacity(1000)

    def subscribe_raw(self, channel: str, handler, queue_capacity: int = 10000):
        """handler(channel, inner payload bytes) for each accepted message (guarded as on a Bus)."""
        if not protected(channel):
            return super().subscribe_raw(channel, handler, queue_capacity)
        self._watch_plain(channel)

        def verified(ch, data):
            got = self.verifier.verify(ch, data)
            if got is not None:
                handler(got[0], got[1])
        verified.__qualname__ = getattr(handler, "__qualname__", "handler")
        sub = self.lc.subscribe(signed_channel(channel), verified)
        sub.set_queue_capacity(queue_capacity)
        return sub

    def subscribe(self, channel: str, lcm_type, handler, queue_capacity: int = 10000):
        """handler(channel, msg) for each accepted message, msg decoded as lcm_type with simbus.decode."""
        if not protected(channel):
            return super().subscribe(channel, lcm_type, handler, queue_capacity)

        def typed(ch, data):   # a key holder's message of the wrong type: BadMessage, counted by the guard
            handler(ch, decode(lcm_type, data))
        typed.__qualname__ = getattr(handler, "__qualname__", "handler")
        return self.subscribe_raw(channel, typed, queue_capacity)


def open_bus(url: str, key_path: str, name: str) -> Bus:
    """A plain Bus without a key file, else an AuthBus signing as NAME@HOST:PID (UserError on a bad key)."""
    if not key_path:
        return Bus(url)
    return AuthBus(url, load_key(key_path), name)


# ---------------------------------------------------------------------------- unwrap a log
@dataclass
class Args:
    log: str = field(default="", metadata={"nargs": "?"})  # LCM log (.lcmlog or .lcmlog.zst) recorded on a bus with keys
    out: str = ""              # write the unwrapped log here (.lcmlog.zst: compressed)
    auth_key: str = ""         # verify with this key file (refused events are dropped; "" = unwrap unverified)


def unwrap(events, key: bytes | None = None, stats: collections.Counter | None = None):
    """(utime, channel, data) of log events, every RESTEER_SIGNED_<X> one replaced by its inner
    message on RESTEER_<X>; with a key only the verified ones (the log's times are the clock)."""
    t = {"now": 0}
    ver = Verifier(key, who="auth", clock=lambda: t["now"], quiet=True) if key else None
    stats = stats if stats is not None else collections.Counter()
    for ev in events:
        inner = plain_channel(ev.channel)
        if inner is None:
            stats["plain"] += 1
            yield ev.utime, ev.channel, ev.data
            continue
        if ver is not None:
            t["now"] = ev.utime
            got = ver.verify(ev.channel, ev.data)
            if got is None:
                stats["refused"] += 1
                continue
            payload = got[1]
        else:
            try:
                payload = signed_message_t.decode(ev.data).payload
            except Exception:
                stats["refused"] += 1
                continue
        stats["unwrapped"] += 1
        yield ev.utime, inner, payload
    if ver is not None:
        stats.update({f"refused_{k}": v for k, v in ver.counts.items()})


def main(args: Args) -> int:
    import lcmlog
    if not args.log or not args.out:
        raise UserError("give a log and --out FILE")
    key = load_key(args.auth_key) if args.auth_key else None
    stats: collections.Counter = collections.Counter()
    events: list = []
    try:
        for e in unwrap(lcmlog.read(args.log), key, stats):
            events.append(e)
    except lcmlog.LogDamage as e:
        print(f"warning: {e}", file=sys.stderr)
    except OSError as e:
        raise UserError(f"{args.log}: {e}") from None
    lcmlog.write(args.out, events)
    print(f"{args.out}: {stats['unwrapped']} signed events unwrapped{' and verified' if key else ' (unverified)'}, "
          f"{stats['plain']} plain copied, {stats['refused']} dropped"
          + "".join(f", {k[8:]} {v}" for k, v in sorted(stats.items()) if k.startswith("refused_")), file=sys.stderr)
    return 0


if __name__ == "__main__":
    from cli import run
    run(main, Args, __doc__)
