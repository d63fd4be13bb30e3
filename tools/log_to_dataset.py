"""Convert LCM logs (collector episode files or lcm-logger recordings) into one dataset file.

    .venv/bin/python tools/log_to_dataset.py data/demos --source demo --only-success --out runs/demos.rsd.zst

Inputs are log files or directories (searched recursively for *.lcmlog and *.lcmlog.zst),
read in sorted path order. RESTEER_OBS (observation_t) and RESTEER_EVENT (event_t) are
decoded, RESTEER_SIM_INFO supplies task names, other channels are ignored; undecodable
messages are counted and reported. Observations are grouped into episodes by (log file,
sim_id, env_id, episode_id); an episode is complete once an observation with episode_over
or its EPISODE_END event is seen. Incomplete episodes (e.g. a truncated log) are dropped,
one stderr line each, and listed in meta["dropped"]. Frame s is observation s paired with
the action executed next (observation s+1's last_action; droid_kitchen: its 7 joint velocities
plus the gripper position (gripper_command + 1) / 2, 8 values). Formats and labels: docs/data.md.
--images also keeps the camera frames (RESTEER_IMAGE_<CAMERA>, image_t): frame s gets, per camera, the
image_t of observation s's own sim, env, episode and step (the last one of a step wins), stored as the
sim's JPEG bytes, or PNG for raw RGB frames; an episode missing one is dropped (record with the sim's
--camera-hz at the control rate: the collectors' --cameras flag does). Without --images the output is
what it always was, byte for byte.
stdout: the path written; stderr: warnings, dropped episodes, a summary line.
"""
from __future__ import annotations

import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

import cli
import dataset
from cli import UserError
import lcmlog
import png

from resteer import event_t, image_t, observation_t, sim_info_t

SOURCES = ("demo", "steergen", "srbc")          # frame/episode `source` codes 0, 1, 2
CONVERTER_VERSION = 2      # 2: no episode_env_id (byte-identical datasets from re-collected demos)
DECODE = {"RESTEER_OBS": observation_t, "RESTEER_EVENT": event_t, "RESTEER_SIM_INFO": sim_info_t}
JOINT_VELOCITY_SCENES = ("droid_kitchen", "droid_real")   # 8-D actions: 7 joint velocities + gripper 0..1
STATE = ("time_s", "qpos", "qvel", "qacc_warmstart", "ctrl", "act", "mocap_pos", "mocap_quat")
IMAGE_PREFIX = "RESTEER_IMAGE_"   # + the camera name in capitals (sim/channels.h)
CAMERA_HZ = {"libero_goal": 20, "droid_kitchen": 15}   # the scenes' control rates: a frame every step
CAMERA_SIZES = (128, 256)         # the collectors' --camera-size range, px


# ---------------------------------------------------------------- recording camera frames (collectors)
def parse_cameras(flag: str, text: str) -> list[str]:
    """The camera names of a collector's --cameras (comma list; "" = none); UserError if malformed."""
    names = [c.strip() for c in text.split(",")] if text else []
    if any(not c or not c.replace("_", "").isalnum() for c in names) or len(set(names)) != len(names):
        raise UserError(f"{flag} {text!r}: want a comma list of distinct camera names, e.g. agentview,wrist")
    return names


def check_camera_flags(cameras: str, camera_size: int) -> None:
    parse_cameras("--cameras", cameras)
    cli.in_range("--camera-size", camera_size, *CAMERA_SIZES)


def sim_camera_args(cameras: str, camera_size: int, scene: str = "libero_goal") -> list[str]:
    """The resteer-sim flags publishing these cameras at every control step ([] without cameras)."""
    if not cameras:
        return []
    return ["--cameras", cameras, "--camera-hz", str(CAMERA_HZ.get(scene, 20)), "--camera-size", str(camera_size)]


def subscribe_images(bus, cameras: str, keep) -> None:
    """Calls keep(channel, data, img) for every decodable image_t of these cameras on the bus (the
    collectors record the ones of their own episodes next to the observations)."""
    def on_image(ch, data):
        try:
            img = image_t.decode(data)
        except Exception:  # counted nowhere: a broken frame drops its episode at conversion
            return
        keep(ch, data, img)
    for cam in parse_cameras("--cameras", cameras):
        bus.subscribe_raw(IMAGE_PREFIX + cam.upper(), on_image)


@dataclass
class Args:
    inputs: list[str] = field(default_factory=list)  # log files and/or directories to search
    out: str = ""                # dataset file to write (suffix .rsd.zst)
    source: str = "demo"         # where the episodes come from: demo, steergen or srbc
    only_success: bool = False   # keep only episodes that succeeded at their final instruction
    progress: bool = False       # \r event counter on stderr
    images: bool = False         # keep the camera frames (RESTEER_IMAGE_*) of every frame

    def check(self) -> None:
        if not self.inputs:
            raise UserError("give one or more log files or directories")
        for p in self.inputs:
            cli.in_path("input", p)
        cli.out_file("--out", self.out)
        cli.choice("--source", self.source, SOURCES)


@dataclass
class Episode:
    key: tuple                   # (sim_id, env_id, episode_id)
    order: int                   # how many episodes with this key came before in the file
    started: bool = False        # EPISODE_START / STATE_SET event seen
    over: bool = False           # observation with episode_over seen
    end: object = None           # the EPISODE_END event
    obs: dict = field(default_factory=dict)  # step -> observation (the last one of a step wins)
    replaced: int = 0            # re-published steps replaced
    last: int = -1               # highest step seen
    images: dict = field(default_factory=dict)  # (camera, step) -> image_t (the last one wins); with --images


def find_logs(inputs: list[str]) -> list[tuple[str, str]]:
    """(path, name relative to its input) of every log, sorted by path, each file once."""
    found: dict[str, str] = {}
    for inp in inputs:
        p = Path(inp)
        if p.is_dir():
            for f in p.rglob("*"):
                if f.is_file() and (f.name.endswith(".lcmlog") or f.name.endswith(".lcmlog.zst")):
                    found.setdefault(str(f), str(f.relative_to(p)))
        elif p.is_file():
            found.setdefault(str(p), p.name)
        else:
            raise UserError(f"{inp}: no such file or directory")
    return sorted(found.items())


PROGRESS = cli.Progress()   # the event counter of --progress (one line per ~5 s when stderr is no terminal)


def read_episodes(path: str, stats: dict, infos: dict, progress: str | None, on_close,
                  images: bool = False) -> str | None:
    """Streams one log: calls on_close(episode) for every episode seen (complete or not),
    as soon as it is over; returns the damage message (or None). images: keep the image_t frames
    (an episode's frames come after its observation of the same step)."""
    open_eps: dict[tuple, Episode] = {}
    seen: dict[tuple, int] = {}

    def start(key, started):
        if key in open_eps:
            on_close(open_eps.pop(key))
        seen[key] = seen.get(key, -1) + 1
        open_eps[key] = Episode(key, seen[key], started=started)
        return open_eps[key]

    damage = None
    try:
        for n, ev in enumerate(lcmlog.read(path)):
            stats["events"] += 1
            if progress is not None and n % 2000 == 0:
                PROGRESS(f"{progress} {n} events".ljust(79))
            t = DECODE.get(ev.channel)
            if t is None and images and ev.channel.startswith(IMAGE_PREFIX):
                t = image_t
            if t is None:
                continue
            try:
                m = t.decode(ev.data)
            except Exception:  # wrong type, truncated or corrupt: count, go on
                stats["undecodable"][ev.channel] = stats["undecodable"].get(ev.channel, 0) + 1
                continue
            if t is sim_info_t:
                infos.setdefault(m.sim_id, m)
                continue
            key = (m.sim_id, m.env_id, m.episode_id)
            if t is image_t:
                stats["images"] = stats.get("images", 0) + 1
                ep = open_eps.get(key)
                if ep is not None and not ep.over and ep.end is None:
                    ep.images[(m.camera, m.step)] = m
                continue
            if t is event_t:
                stats["lcm_events"] += 1
                if m.type in (event_t.EPISODE_START, event_t.STATE_SET):
                    start(key, True)
                elif m.type == event_t.EPISODE_END and key in open_eps:
                    open_eps[key].end = m
                continue
            stats["observations"] += 1
            ep = open_eps.get(key)
            if ep is None or ep.over or ep.end is not None or m.step < ep.last:
                ep = start(key, False)
            if m.step in ep.obs:
                ep.replaced += 1
            ep.obs[m.step] = m
            ep.last = max(ep.last, m.step)
            ep.over = ep.over or m.episode_over
    except lcmlog.LogDamage as e:
        damage = str(e)
    for ep in open_eps.values():
        on_close(ep)
    return damage


def problem(ep: Episode) -> str | None:
    """Why an episode cannot be used, or None."""
    if not (ep.over or ep.end is not None):
        return "incomplete (no episode_over observation or EPISODE_END event)"
    steps = sorted(ep.obs)
    if len(steps) < 2:
        return "fewer than two observations, no frames"
    if not ep.started and steps[0] != 0:
        return f"log starts mid-episode (first step {steps[0]}, no start event)"
    if steps[-1] - steps[0] + 1 != len(steps):
        return f"{steps[-1] - steps[0] + 1 - len(steps)} missing steps (lost messages?)"
    return None


def image_bytes(img) -> bytes:
    """The stored form of one image_t: the sim's JPEG bytes as they are, raw RGB as PNG (lossless)."""
    if img.encoding == image_t.JPEG:
        return bytes(img.data)
    if img.encoding == image_t.RAW_RGB and img.size == img.width * img.height * 3:
        return png.encode(np.frombuffer(bytes(img.data), np.uint8).reshape(img.height, img.width, 3))
    raise ValueError(f"camera {img.camera} step {img.step}: encoding {img.encoding}, {img.size} bytes "
                     f"for {img.width}x{img.height}")


def frame_images(ep: Episode) -> tuple[dict, dict] | str:
    """({camera: [bytes per frame]}, {camera: [height, width]}) of an episode's frames, or why not."""
    steps = sorted(ep.obs)[:-1]          # the frames; the final observation needs no image
    cams = sorted({c for c, _ in ep.images})
    if not cams:
        return "no camera frames (record with the sim's --cameras; collectors: --cameras)"
    out, sizes = {}, {}
    for cam in cams:
        imgs = [ep.images.get((cam, s)) for s in steps]
        missing = [s for s, i in zip(steps, imgs) if i is None]
        if missing:
            return (f"{len(missing)} frames without a '{cam}' camera frame (first: step {missing[0]}; "
                    "record with --camera-hz at the control rate)")
        if len({(i.width, i.height) for i in imgs}) != 1:
            return f"camera '{cam}' changes size within the episode"
        try:
            out[cam] = [image_bytes(i) for i in imgs]
        except ValueError as e:
            return str(e)
        sizes[cam] = [imgs[0].height, imgs[0].width]
    return out, sizes


def layout_of(o) -> dict:
    s = o.state
    return {"scene": o.scene, "n_joints": o.n_joints, "object_names": list(o.object_names),
            "fixture_names": list(o.fixture_names), "n_tasks": o.n_tasks,
            "fixture_joint_names": list(o.fixture_joint_names),
            "state_sizes": [s.nq, s.nv, s.nu, s.na, s.nmocap]}


def state_arrays(obs: list, prefix: str) -> dict:
    n, s0 = len(obs), obs[0].state
    shapes = {"time_s": (), "qpos": (s0.nq,), "qvel": (s0.nv,), "qacc_warmstart": (s0.nv,),
              "ctrl": (s0.nu,), "act": (s0.na,), "mocap_pos": (s0.nmocap, 3),
              "mocap_quat": (s0.nmocap, 4)}
    return {prefix + k: np.array([getattr(o.state, k) for o in obs], np.float64).reshape(n, *shapes[k])
            for k in STATE}


def episode_arrays(ep: Episode, source: int) -> tuple[dict, dict]:
    """Per-frame arrays and per-episode values of one complete, gap-free episode."""
    obs = [ep.obs[s] for s in sorted(ep.obs)]
    fr, nxt, fin = obs[:-1], obs[1:], obs[-1]
    n = len(fr)

    def f32(name, *shape):
        return np.array([getattr(o, name) for o in fr], np.float32).reshape(n, *shape)

    action = np.array([o.last_action for o in nxt], np.float32).reshape(n, 7)
    if fr[0].scene in JOINT_VELOCITY_SCENES:   # last_action holds the joint velocities; the gripper position
        grip = (np.array([o.gripper_command for o in nxt], np.float32) + 1) / 2   # from its -1..1 command
        action = np.c_[action, grip]
    closed = action[:, -1] > (0.5 if action.shape[1] == 8 else 0)
    stage = np.zeros(n, np.int8)
    if closed.any():
        c = int(np.argmax(closed))
        reopen = np.nonzero(~closed[c:])[0]
        r = c + int(reopen[0]) if len(reopen) else n
        stage[c:r], stage[r:] = 1, 2
    eef = np.array([o.eef_pos for o in obs], np.float64)
    seg = np.linalg.norm(np.diff(eef, axis=0), axis=1)
    o0 = fr[0]
    frames = {
        "step": np.array([o.step for o in fr], np.int32),
        "task_id": np.array([o.task_index for o in fr], np.int16),
        "source": np.full(n, source, np.int8), "stage": stage,
        "dist_to_go_m": np.cumsum(seg[::-1])[::-1].astype(np.float32),
        "action": action, "eef_pos": f32("eef_pos", 3), "eef_quat": f32("eef_quat", 4),
        "gripper_opening_m": f32("gripper_opening_m"), "gripper_command": f32("gripper_command"),
        "joint_pos": f32("joint_pos", o0.n_joints), "joint_vel": f32("joint_vel", o0.n_joints),
        "object_pose": f32("object_pose", o0.n_objects, 7),
        "fixture_pose": f32("fixture_pose", o0.n_fixtures, 7),
        "fixture_joint_pos": f32("fixture_joint_pos", o0.n_fixture_joints),
        "task_success": np.array([o.task_success for o in fr], bool).reshape(n, o0.n_tasks),
        **state_arrays(fr, "state_"),
    }
    if ep.end is not None:
        success = bool(ep.end.success)
    else:
        success = 0 <= fin.task_index < fin.n_tasks and bool(fin.task_success[fin.task_index])
    episode = {
        "episode_id": np.int64(ep.key[2]), "episode_layout_seed": np.int64(o0.layout_seed),
        "episode_frame_count": np.int32(n),     # no env slot: that is scheduling, and the same episodes give the same bytes
        "episode_step_start": np.int32(o0.step), "episode_success": np.bool_(success),
        "episode_task_id": np.int16(fin.task_index), "episode_source": np.int8(source),
        "episode_end_reason": np.int8(ep.end.end_reason if ep.end is not None else 0),
        "final_eef_pos": np.array(fin.eef_pos, np.float32),
        **{k: v[0] for k, v in state_arrays([fin], "final_state_").items()},
    }
    return frames, episode


def summarize(ep: Episode, source: int, images: bool = False) -> dict:
    """What convert needs of one episode (its arrays if usable), so its messages can go."""
    r = {"key": ep.key, "order": ep.order, "why": problem(ep), "replaced": ep.replaced}
    if r["why"] is None and images:
        got = frame_images(ep)
        if isinstance(got, str):
            r["why"] = got
        else:
            r["images"], r["image_sizes"] = got
    if r["why"] is None:
        r["layout"] = layout_of(ep.obs[min(ep.obs)])
        if images:
            r["layout"]["cameras"] = r["image_sizes"]
        r["pairs"] = {o.task_index: o.instruction for o in ep.obs.values() if o.task_index >= 0}
        try:
            r["frames"], r["episode"] = episode_arrays(ep, source)
        except ValueError:  # ragged: a reshape did not fit
            r["why"] = "array sizes change within the episode"
    return r


def convert(args: Args) -> tuple[dict, dict]:
    """(arrays, meta) of the dataset made from args.inputs; pure apart from reading files."""
    if args.source not in SOURCES:
        raise UserError(f"unknown source {args.source!r} (one of {', '.join(SOURCES)})")
    logs = find_logs(args.inputs)
    if not logs:
        raise UserError("no *.lcmlog or *.lcmlog.zst files in " + " ".join(args.inputs))
    source = SOURCES.index(args.source)
    stats = {"files": len(logs), "events": 0, "lcm_events": 0, "observations": 0,
             "undecodable": {}, "replaced_steps": 0, "episodes_seen": 0, "not_success": 0}
    infos: dict = {}
    files, dropped, frames, episodes, sims, names = [], [], [], [], [], []
    layout, instr, images = None, {}, {}
    for i, (path, name) in enumerate(logs):
        tag = f"[{i + 1}/{len(logs)}] {name}" if args.progress else None
        recs: list[dict] = []
        n0 = stats["lcm_events"]
        damage = read_episodes(path, stats, infos, tag, lambda ep: recs.append(summarize(ep, source, args.images)),
                               images=args.images)
        # no file checksum: logs hold wall-clock utimes, and the same seeds must give the same bytes
        files.append({"name": name, "lcm_events": stats["lcm_events"] - n0, "damage": damage})
        if damage:
            print(f"warning: {damage}", file=sys.stderr)
        for r in sorted(recs, key=lambda r: (r["key"], r["order"])):  # not in bus order
            stats["episodes_seen"] += 1
            why, key = r["why"], r["key"]
            if why and why.startswith("incomplete") and damage:
                why += "; log damaged"
            if why is None and layout is not None and r["layout"] != layout:
                why = "scene layout (names or sizes, or cameras with --images) differs from the first episode"
            if why is None and any(instr.get(t, text) != text for t, text in r["pairs"].items()):
                why = "task index / instruction pairs contradict earlier episodes"
            if why is not None:
                dropped.append({"file": name, "sim_id": key[0], "env_id": key[1],
                                "episode_id": key[2], "reason": why})
                print(f"dropped: {name} sim {key[0]} env {key[1]} episode {key[2]}: {why}",
                      file=sys.stderr)
                continue
            if args.only_success and not r["episode"]["episode_success"]:
                stats["not_success"] += 1
                continue
            layout = layout or r["layout"]
            instr.update(r["pairs"])
            stats["replaced_steps"] += r["replaced"]
            frames.append(r["frames"])
            episodes.append(r["episode"])
            if args.images:
                for cam, imgs in r["images"].items():
                    images.setdefault(cam, []).extend(imgs)
            sims.append(key[0])
            names.append(name)
    if args.progress:
        PROGRESS.done()
    for ch, n in sorted(stats["undecodable"].items()):
        print(f"warning: {n} undecodable messages on {ch}", file=sys.stderr)
    if not episodes:
        raise UserError(f"no episodes to write ({len(dropped)} dropped, "
                        f"{stats['not_success']} unsuccessful)")
    arrays = {k: np.concatenate([f[k] for f in frames]) for k in frames[0]}
    arrays.update({k: np.stack([e[k] for e in episodes]) for k in episodes[0]})
    counts = np.array([len(f["step"]) for f in frames], np.int64)
    arrays["episode_frame_start"] = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    arrays["episode"] = np.repeat(np.arange(len(episodes), dtype=np.int32), counts)
    for cam, imgs in images.items():
        arrays.update(dataset.pack_images(cam, imgs))
    # task texts: observed (index, instruction) pairs, completed by the sim's sim_info_t
    n_tasks = layout["n_tasks"]
    tasks, task_names = [instr.get(t, "") for t in range(n_tasks)], [""] * n_tasks
    info = next((infos[s] for s in sims if s in infos), next(iter(infos.values()), None))
    if info is not None and info.n_tasks == n_tasks:
        task_names = list(info.task_names)
        tasks = [t or text for t, text in zip(tasks, info.task_instructions)]
    stats.update(episodes=len(episodes), frames=int(counts.sum()), dropped=len(dropped))
    opts = {k: v for k, v in asdict(args).items() if k not in ("inputs", "out", "progress", "images")}
    if args.images:     # only then: a dataset without images keeps its bytes (and format_version 1)
        opts["images"] = True
        stats["images"] = stats.get("images", 0)
    meta = {k: layout[k] for k in ("scene", "object_names", "fixture_names", "fixture_joint_names")}
    meta.update(kind="frames", converter="tools/log_to_dataset.py", converter_version=CONVERTER_VERSION,
                task_instructions=tasks, task_names=task_names, source_names=list(SOURCES),
                episode_sim_ids=sims, episode_files=names, files=files, dropped=dropped,
                counts=stats, options=opts)
    if args.images:
        meta["images"] = {"cameras": sorted(images), "size": {c: layout["cameras"][c] for c in sorted(images)},
                          "storage": "JPEG (the sim's bytes) or PNG (raw RGB frames) file per frame and camera",
                          "aligned": "frame s: the image_t of observation s's sim, env, episode and step"}
    return arrays, meta


def main(args: Args) -> int:
    if not args.out:
        raise UserError("--out is required")
    arrays, meta = convert(args)
    try:
        dataset.save(args.out, arrays, meta)
    except OSError as e:
        raise UserError(f"cannot write {args.out}: {e}") from None
    c = meta["counts"]
    print(f"{args.out}: {c['episodes']} episodes, {c['frames']} frames from {c['files']} logs "
          f"({c['dropped']} dropped, {c['not_success']} unsuccessful skipped)", file=sys.stderr)
    print(args.out)
    return 0


if __name__ == "__main__":
    import argparse
    p = cli.ArgParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)   # one-line errors
    p.add_argument("inputs", nargs="+", help="log files or directories")
    p.add_argument("--out", required=True, help="dataset file to write (.rsd.zst; required)")
    p.add_argument("--source", choices=SOURCES, default="demo", help="origin of the episodes (default: 'demo')")
    p.add_argument("--only-success", action="store_true", help="keep only successful episodes (default: keep all)")
    p.add_argument("--images", action="store_true", help="keep the camera frames (RESTEER_IMAGE_*) of every "
                   "frame; episodes missing one are dropped (default: no images)")
    p.add_argument("--no-progress", action="store_true", help="no progress counter on stderr (default: a counter when stderr is a terminal)")
    a = p.parse_args()
    args = cli.check_args(Args(a.inputs, a.out, a.source, a.only_success,
                               progress=sys.stderr.isatty() and not a.no_progress, images=a.images))
    try:
        sys.exit(main(args))
    except UserError as e:
        cli.fail(e, 1)
