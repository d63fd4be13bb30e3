r"""Render an episode log as an animated GIF (or MP4): camera frames, step, instruction, the switch.

    .venv/bin/python tools/record_episode.py --switch-step 40 --switch-to "put the bowl on the stove" \
        --out runs/bowl.lcmlog.zst                                      # needs a sim with --cameras
    .venv/bin/python tools/render_episode.py --log runs/bowl.lcmlog.zst --out bowl.gif
    .venv/bin/python tools/render_episode.py --log base.lcmlog.zst --side-by-side resteer.lcmlog.zst \
        --labels base,ReSteer --out docs/figures/base_vs_resteer.gif

Reads an LCM log (plain or .lcmlog.zst, e.g. from tools/record_episode.py or lcm-logger) and
picks one episode (the first in the log, or --episode-id / --env). Each frame shows the chosen
cameras (RESTEER_IMAGE_<CAMERA>, JPEG or raw RGB) side by side under a header with the step and
the instruction in force (from the observation of that step). At a switch (a step whose
instruction differs from the previous step's) the panel's border turns orange and the header
reads "switch -> <new instruction>" for --switch-mark-s simulated seconds. --side-by-side puts
a second episode next to the first, aligned by step. Playback is real time (20 control steps per
second) times --speed. Outputs are written atomically; stdout gets one JSON summary line.
"""
from __future__ import annotations

import io
import json
import os
import shutil
import subprocess
import tempfile
from dataclasses import dataclass

import numpy as np
from PIL import Image, ImageDraw, ImageFont

import cli
import lcmlog
from cli import UserError
from openpi_backend import decode_image
from simbus import IMAGE_PREFIX, OBS, SIM_INFO, decode

from resteer import image_t, observation_t, sim_info_t

BORDER_PX = 4
BORDER_RGB = (60, 60, 60)         # normal panel border
SWITCH_RGB = (255, 140, 0)        # border and banner while a switch is marked
HEADER_RGB = (20, 20, 20)
TEXT_RGB = (235, 235, 235)
SUCCESS_RGB = (90, 220, 90)
CONTROL_HZ = 20.0                 # control steps per simulated second, unless the log's sim_info says
END_HOLD_S = 1.0                  # the last frame stays this long before the GIF loops


@dataclass
class Args:
    log: str = ""                # the episode log (.lcmlog or .lcmlog.zst)
    out: str = "episode.gif"     # GIF to write ("" = none)
    mp4: str = ""                # also write an MP4 here (needs ffmpeg on PATH or OpenCV)
    episode_id: int = -1         # episode to render (-1 = the first in the log)
    env: int = -1                # env to render (-1 = that of the first observation)
    cameras: str = ""            # comma list of cameras, left to right ("" = all in the log)
    side_by_side: str = ""       # a second episode log to show on the right (same options)
    labels: str = ""             # comma list of panel labels, e.g. "base,ReSteer"
    speed: float = 1.0           # playback speed (1 = real time)
    switch_mark_s: float = 1.0   # mark a switch for this many simulated seconds
    scale: int = 1               # enlarge camera images by this integer factor
    lcm_url: str = ""            # unused (reads a log); accepted like every tool's

    def check(self) -> None:
        if not self.log:
            raise UserError("--log LOG is required (an episode log, e.g. from tools/record_episode.py)")
        cli.in_file("--log", self.log)
        if self.side_by_side:
            cli.in_file("--side-by-side", self.side_by_side)
        if not self.out and not self.mp4:
            raise UserError("nothing to write: give --out x.gif and/or --mp4 x.mp4")
        for name, path in (("--out", self.out), ("--mp4", self.mp4)):
            if path:
                cli.out_file(name, path)
        if self.episode_id < -1 or self.env < -1:
            raise UserError(f"--episode-id and --env must be >= 0 (or -1), got {self.episode_id} and {self.env}")
        n = 1 + bool(self.side_by_side)
        if self.labels and len(self.labels.split(",")) != n:
            raise UserError(f"--labels has {len(self.labels.split(','))} names for {n} episodes")
        cli.positive("--speed", self.speed)
        cli.nonneg("--switch-mark-s", self.switch_mark_s)
        cli.in_range("--scale", self.scale, 1, 16)


class Episode:
    """Frames, instructions and switches of one episode of a log."""

    def __init__(self, path: str, args: Args):
        self.path, self.control_hz = path, CONTROL_HZ
        obs: dict = {}                      # step -> (instruction, success of it)
        frames: dict = {}                   # step -> camera -> image_t
        cams: list = []
        self.key = None
        try:
            for ev in lcmlog.read(path):
                if ev.channel == SIM_INFO:
                    self.control_hz = decode(sim_info_t, ev.data).control_hz or CONTROL_HZ
                elif ev.channel == OBS:
                    o = decode(observation_t, ev.data)
                    if self._mine(o, args):
                        ok = 0 <= o.task_index < o.n_tasks and o.task_success[o.task_index]
                        obs[o.step] = (o.instruction, bool(ok))  # the last observation of a step wins
                elif ev.channel.startswith(IMAGE_PREFIX):
                    m = decode(image_t, ev.data)
                    if self.key and (m.sim_id, m.env_id, m.episode_id) == self.key:
                        frames.setdefault(m.step, {})[m.camera] = m
                        cams += [] if m.camera in cams else [m.camera]
        except lcmlog.LogDamage as e:
            raise UserError(f"{e}: the log is damaged; record it again") from None
        except OSError as e:
            raise UserError(f"cannot read {path}: {e.strerror}") from None
        except ValueError as e:
            raise UserError(f"{path}: cannot decode a message: {e}") from None
        if self.key is None:
            raise UserError(f"{path}: no observations{self._which(args)} on {OBS}")
        want = [c for c in args.cameras.split(",") if c] or cams
        missing = [c for c in want if c not in cams]
        if missing or not want:
            raise UserError(f"{path}: no frames of camera(s) {', '.join(missing) or 'any'} for episode "
                            f"{self.key[2]} (cameras in the log: {', '.join(cams) or 'none'}; record with "
                            "a sim started with --cameras agentview,wrist --camera-hz H)")
        self.cameras = want
        self.steps, self.images, last = [], [], {}
        for step in sorted(frames):   # a camera missing at a step shows its previous frame
            try:
                last.update({c: decode_image(m) for c, m in frames[step].items() if c in want})
            except ValueError as e:
                raise UserError(f"{path}: step {step}: {e}") from None
            if len(last) == len(want):
                self.steps.append(step)
                self.images.append(np.concatenate([last[c] for c in want], axis=1))
        if not self.steps:
            raise UserError(f"{path}: no step has frames of every camera ({', '.join(want)})")
        self.obs = obs
        self.switches = [s for p, s in zip(sorted(obs), sorted(obs)[1:]) if obs[s][0] != obs[p][0]]

    def _mine(self, o, args) -> bool:
        if self.key is None and args.env in (-1, o.env_id) and args.episode_id in (-1, o.episode_id):
            self.key = (o.sim_id, o.env_id, o.episode_id)
        return (o.sim_id, o.env_id, o.episode_id) == self.key

    @staticmethod
    def _which(args) -> str:
        return "".join([f" of episode {args.episode_id}" if args.episode_id >= 0 else "",
                        f" of env {args.env}" if args.env >= 0 else ""])

    def at(self, step: int):
        """(frame index, obs step) of the latest frame at or before step (the first one before it);
        the last frame goes with the episode's final observation, so it shows how the episode ended."""
        i = max(0, int(np.searchsorted(self.steps, step, side="right")) - 1)
        if i == len(self.steps) - 1:
            return i, max(self.obs)
        known = [s for s in self.obs if s <= self.steps[i]]
        return i, max(known) if known else min(self.obs)

    def switch_at(self, step: int, mark_steps: int):
        """The switch step being marked at step, or None."""
        hits = [k for k in self.switches if k <= step < k + mark_steps]
        return hits[-1] if hits else None


def _font(px: int):
    return ImageFont.load_default(size=px)


def _fit(draw, text: str, font, width: int) -> str:
    """text cut with an ellipsis to fit width pixels."""
    if draw.textlength(text, font=font) <= width:
        return text
    while text and draw.textlength(text + "...", font=font) > width:
        text = text[:-1]
    return text + "..."


def panel(ep: Episode, step: int, label: str, mark_steps: int, scale: int) -> Image.Image:
    """One episode's frame at step: header (label, step, instruction) over the cameras, in a border."""
    i, s = ep.at(step)
    img = Image.fromarray(ep.images[i])
    if scale > 1:
        img = img.resize((img.width * scale, img.height * scale), Image.NEAREST)
    font_px = max(9, min(14, img.width // 22))
    font = _font(font_px)
    line_px = font_px + 4
    w, h = img.width + 2 * BORDER_PX, img.height + 2 * line_px + 2 * BORDER_PX
    k = ep.switch_at(ep.steps[i], mark_steps)
    out = Image.new("RGB", (w, h), SWITCH_RGB if k is not None else BORDER_RGB)
    d = ImageDraw.Draw(out)
    inner = img.width
    d.rectangle([BORDER_PX, BORDER_PX, BORDER_PX + inner - 1, BORDER_PX + 2 * line_px - 1], fill=HEADER_RGB)
    instruction, ok = ep.obs[s]
    head = f"{label}  step {max(s, ep.steps[i])}" if label else f"step {max(s, ep.steps[i])}"
    d.text((BORDER_PX + 3, BORDER_PX + 2), head, font=font, fill=TEXT_RGB)
    if ok:
        d.text((BORDER_PX + inner - 3, BORDER_PX + 2), "success", font=font, fill=SUCCESS_RGB, anchor="ra")
    y2 = BORDER_PX + line_px
    if k is not None:
        d.rectangle([BORDER_PX, y2, BORDER_PX + inner - 1, y2 + line_px - 1], fill=SWITCH_RGB)
        d.text((BORDER_PX + 3, y2 + 2), _fit(d, f"switch -> {instruction}", font, inner - 6), font=font,
               fill=(0, 0, 0))
    else:
        d.text((BORDER_PX + 3, y2 + 2), _fit(d, instruction, font, inner - 6), font=font, fill=TEXT_RGB)
    out.paste(img, (BORDER_PX, BORDER_PX + 2 * line_px))
    return out


def render(eps: list, labels: list, args: Args):
    """The frames (PIL images) and their durations in ms."""
    hz = eps[0].control_hz
    mark_steps = max(1, int(round(args.switch_mark_s * hz)))
    timeline = sorted(set().union(*(e.steps for e in eps)))
    heights = [e.images[0].shape[0] for e in eps]
    frames = []
    for step in timeline:
        parts = [panel(e, step, lab, mark_steps, args.scale * max(heights) // h if h else 1)
                 for e, lab, h in zip(eps, labels, heights)]
        f = Image.new("RGB", (sum(p.width for p in parts), max(p.height for p in parts)), BORDER_RGB)
        x = 0
        for p in parts:
            f.paste(p, (x, 0))
            x += p.width
        frames.append(f)
    gaps = np.diff(timeline + [timeline[-1] + 1]) if len(timeline) > 1 else np.array([1])
    gaps[-1] = max(1, int(np.median(gaps[:-1]))) if len(gaps) > 1 else 1
    ms = [max(20, int(round(g * 1000.0 / hz / args.speed))) for g in gaps]
    ms[-1] += int(END_HOLD_S * 1000)
    return frames, ms


def write_gif(path: str, frames: list, ms: list) -> None:
    buf = io.BytesIO()
    frames[0].save(buf, format="GIF", save_all=True, append_images=frames[1:], duration=ms, loop=0)
    lcmlog.write_atomic(path, buf.getvalue())


def write_mp4(path: str, frames: list, ms: list) -> str:
    """Constant-rate MP4 (each frame repeated for its duration); returns the encoder used."""
    base = min(ms)
    fps = 1000.0 / base
    w, h = frames[0].size
    w2, h2 = w + w % 2, h + h % 2  # H.264 wants even sizes
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=d, prefix=".tmp-", suffix=".mp4")
    os.close(fd)
    seq = [np.asarray(f.crop((0, 0, w2, h2))) for f, t in zip(frames, ms) for _ in range(max(1, round(t / base)))]
    try:
        if shutil.which("ffmpeg"):
            cmd = ["ffmpeg", "-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{w2}x{h2}",
                   "-r", f"{fps:.3f}", "-i", "-", "-pix_fmt", "yuv420p", "-vcodec", "libx264", tmp]
            r = subprocess.run(cmd, input=b"".join(a.tobytes() for a in seq), capture_output=True)
            if r.returncode:
                raise UserError(f"ffmpeg failed: {r.stderr.decode(errors='replace').strip()[-300:]}")
            used = "ffmpeg"
        else:
            try:
                import cv2
            except ImportError:
                raise UserError("MP4 needs ffmpeg on PATH (apt-get install ffmpeg) or OpenCV's Python "
                                "bindings; write a GIF instead (--out x.gif)") from None
            vw = cv2.VideoWriter(tmp, cv2.VideoWriter_fourcc(*"mp4v"), fps, (w2, h2))
            if not vw.isOpened():
                raise UserError("OpenCV cannot open an MP4 writer (mp4v)")
            for a in seq:
                vw.write(a[:, :, ::-1].copy())
            vw.release()
            used = "opencv"
        os.replace(tmp, path)
        return used
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def main(args: Args) -> dict:
    if not args.log:
        raise UserError("--log LOG is required (an episode log, e.g. from tools/record_episode.py)")
    if not args.out and not args.mp4:
        raise UserError("nothing to write: give --out x.gif and/or --mp4 x.mp4")
    if args.speed <= 0 or args.scale < 1:
        raise UserError("--speed must be > 0 and --scale >= 1")
    eps = [Episode(p, args) for p in [args.log, args.side_by_side] if p]
    labels = [s.strip() for s in args.labels.split(",")] if args.labels else []
    if labels and len(labels) != len(eps):
        raise UserError(f"--labels has {len(labels)} names for {len(eps)} episodes")
    labels = labels or [""] * len(eps)
    frames, ms = render(eps, labels, args)
    summary = {"frames": len(frames), "width": frames[0].width, "height": frames[0].height,
               "duration_s": round(sum(ms) / 1000.0, 2), "switches": [e.switches for e in eps],
               "episodes": [list(e.key) for e in eps], "cameras": [e.cameras for e in eps]}
    if args.out:
        write_gif(args.out, frames, ms)
        summary["gif"] = args.out
    if args.mp4:
        summary["mp4_encoder"] = write_mp4(args.mp4, frames, ms)
        summary["mp4"] = args.mp4
    return summary


if __name__ == "__main__":
    from cli import run
    run(lambda a: print(json.dumps(main(a))), Args, __doc__)
