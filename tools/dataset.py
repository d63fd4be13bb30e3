"""The ReSteer dataset format (`.rsd.zst`): named numpy arrays plus JSON metadata.

    .venv/bin/python tools/dataset.py runs/demos.rsd.zst          # summary on stdout
    .venv/bin/python -c 'import dataset; a, m = dataset.load("runs/demos.rsd.zst"); print(a["action"].shape)'
    .venv/bin/python tools/dataset.py runs/srbc/round-00/srbc.rsd.zst --from-switch runs/srbc_after.rsd.zst
    .venv/bin/python tools/dataset.py runs/srbc_after.rsd.zst --split-step-start runs/srbc_by_k   # kNNN.rsd.zst per switch step
    .venv/bin/python tools/dataset.py runs/srbc_after.rsd.zst --fastest runs/srbc_fast.rsd.zst    # each target's faster half
    .venv/bin/python tools/dataset.py data/steergen_follow_v4/steergen.rsd.zst --split-task runs/bridges_by_task  # tNN.rsd.zst per target

A dataset file is one zstd frame (python `zstandard`, level LEVEL) holding an uncompressed
zip: one `NAME.npy` member per array (numpy's own .npy format, like an .npz) and one
`meta.json` member. It is written deterministically (members sorted by name, fixed zip
timestamps 1980-01-01 00:00:00 and attributes, fixed compression level, single-threaded
zstd, sorted JSON keys) and atomically (temp file + rename, `lcmlog.write_atomic`), so the
same content always gives byte-identical files. Loading never unpickles: object arrays
cannot be saved and arrays are read with `np.load(..., allow_pickle=False)`.
meta always has `format: "resteer-dataset"` and `format_version`: 1 for datasets without camera
frames (their bytes are what they always were), 2 for datasets with them (log_to_dataset.py --images):
per camera C, `image_C_bytes` (uint8, every frame's JPEG or PNG file, concatenated) and `image_C_offset`
(int64, N + 1: frame f's file is bytes[offset[f]:offset[f + 1]]). Version-1 files load unchanged.

    rgb = dataset.image(arrays, "agentview", f)      # uint8 H x W x 3 of frame f (its observation's image)

See docs/data.md.
"""
from __future__ import annotations

import hashlib
import io
import json
import sys
import zipfile
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zstandard

import lcmlog

FORMAT = "resteer-dataset"
FORMAT_VERSION = 2          # 2: camera frames (image_<camera>_bytes / _offset); written only with them
PLAIN_VERSION = 1           # the version of a dataset without camera frames (unchanged bytes)
IMAGE_BYTES, IMAGE_OFFSET = "_bytes", "_offset"   # image_<camera> + these: the two arrays of one camera
SUFFIX = ".rsd.zst"
LEVEL = 9                        # zstd level, fixed so that output bytes are reproducible
META = "meta.json"
_DATE = (1980, 1, 1, 0, 0, 0)    # the earliest zip timestamp; never the wall clock
MAX_BYTES = 64 << 30             # refuse to decompress more than this (a corrupt header)


def _jsonable(x):
    """numpy scalars/arrays inside meta -> plain JSON values."""
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, np.generic):
        return x.item()
    return x


def _member(name: str) -> zipfile.ZipInfo:
    zi = zipfile.ZipInfo(name, date_time=_DATE)
    zi.compress_type = zipfile.ZIP_STORED
    zi.create_system = 3                 # unix, whatever the host
    zi.external_attr = 0o644 << 16
    return zi


def encode(arrays: dict[str, np.ndarray], meta: dict) -> bytes:
    """The bytes of a dataset file (what save writes)."""
    members = {}
    for name, a in arrays.items():
        if not name or "/" in name or name.startswith(".") or name + ".npy" == META:
            raise ValueError(f"bad array name {name!r}")
        a = np.ascontiguousarray(a)
        if a.dtype.hasobject:
            raise ValueError(f"array {name!r} has dtype {a.dtype}: object arrays need pickle")
        buf = io.BytesIO()
        np.save(buf, a, allow_pickle=False)
        members[name + ".npy"] = buf.getvalue()
    m = dict(_jsonable(meta))
    m["format"], m["format_version"] = FORMAT, (FORMAT_VERSION if cameras(arrays) else PLAIN_VERSION)
    members[META] = json.dumps(m, sort_keys=True, indent=1, allow_nan=False).encode() + b"\n"
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", zipfile.ZIP_STORED, allowZip64=True) as zf:
        for name in sorted(members):
            zf.writestr(_member(name), members[name])
    cctx = zstandard.ZstdCompressor(level=LEVEL, write_content_size=True, threads=0)
    return cctx.compress(out.getvalue())


def save(path: str, arrays: dict[str, np.ndarray], meta: dict) -> None:
    """Write a dataset atomically; the same arrays and meta give byte-identical files."""
    lcmlog.write_atomic(str(path), encode(arrays, meta))


def decode(data: bytes) -> tuple[dict[str, np.ndarray], dict]:
    try:
        raw = zstandard.ZstdDecompressor().decompress(data, max_output_size=MAX_BYTES)
    except zstandard.ZstdError as e:
        raise ValueError(f"not a zstd-compressed dataset: {e}") from None
    try:
        zf = zipfile.ZipFile(io.BytesIO(raw))
        meta = json.loads(zf.read(META))
    except (zipfile.BadZipFile, KeyError, json.JSONDecodeError) as e:
        raise ValueError(f"not a {FORMAT} file: {e}") from None
    if meta.get("format") != FORMAT:
        raise ValueError(f"not a {FORMAT} file (format {meta.get('format')!r})")
    if not isinstance(meta.get("format_version"), int) or meta["format_version"] > FORMAT_VERSION:
        raise ValueError(f"{FORMAT} version {meta.get('format_version')} is newer than this "
                         f"reader ({FORMAT_VERSION})")
    arrays = {}
    for name in zf.namelist():
        if name.endswith(".npy"):
            arrays[name[:-4]] = np.load(io.BytesIO(zf.read(name)), allow_pickle=False)
    return arrays, meta


def load(path: str) -> tuple[dict[str, np.ndarray], dict]:
    """(arrays, meta) of a dataset file; ValueError if it is not one."""
    with open(path, "rb") as f:
        return decode(f.read())


# ---------------------------------------------------------------------------- camera frames
def pack_images(camera: str, files: list[bytes]) -> dict[str, np.ndarray]:
    """The two arrays of one camera from its per-frame image files (JPEG or PNG bytes, one per frame)."""
    if not camera or not camera.replace("_", "").isalnum():
        raise ValueError(f"bad camera name {camera!r}")
    lengths = np.array([len(f) for f in files], np.int64)
    offset = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    data = np.frombuffer(b"".join(files), np.uint8) if files else np.zeros(0, np.uint8)
    return {f"image_{camera}{IMAGE_BYTES}": data, f"image_{camera}{IMAGE_OFFSET}": offset}


def cameras(arrays: dict) -> list[str]:
    """The cameras whose frames the dataset holds (sorted; [] for a dataset without images)."""
    return sorted(n[len("image_"):-len(IMAGE_OFFSET)] for n in arrays
                  if n.startswith("image_") and n.endswith(IMAGE_OFFSET)
                  and "image_" + n[len("image_"):-len(IMAGE_OFFSET)] + IMAGE_BYTES in arrays)


def image_file(arrays: dict, camera: str, frame: int) -> bytes:
    """Frame `frame`'s stored image file (JPEG or PNG bytes) of `camera`."""
    if camera not in cameras(arrays):
        raise KeyError(f"no camera {camera!r} in this dataset (cameras: {', '.join(cameras(arrays)) or 'none'})")
    off = arrays[f"image_{camera}{IMAGE_OFFSET}"]
    if not 0 <= frame < len(off) - 1:
        raise IndexError(f"frame {frame} out of range (0 .. {len(off) - 2})")
    return arrays[f"image_{camera}{IMAGE_BYTES}"][int(off[frame]):int(off[frame + 1])].tobytes()


def image(arrays: dict, camera: str, frame: int) -> np.ndarray:
    """uint8 H x W x 3 (top row first, as image_t) of frame `frame`'s observation, camera `camera`."""
    from PIL import Image
    with Image.open(io.BytesIO(image_file(arrays, camera, frame))) as im:
        return np.asarray(im.convert("RGB"), dtype=np.uint8)


def _keep_images(arrays: dict, out: dict, keep: np.ndarray) -> None:
    """keep_frames for the camera arrays: the kept frames' files, re-packed."""
    for cam in cameras(arrays):
        off = arrays[f"image_{cam}{IMAGE_OFFSET}"]
        if len(off) != len(keep) + 1:
            raise ValueError(f"camera {cam!r} has {len(off) - 1} frames, not {len(keep)}")
        out.update(pack_images(cam, [image_file(arrays, cam, f) for f in np.nonzero(keep)[0]]))


# ---------------------------------------------------------------------------- filters
def _take(arrays: dict[str, np.ndarray], frames: np.ndarray, episodes: np.ndarray | None) -> dict[str, np.ndarray]:
    """The frames where `frames` holds and, if `episodes` is given, the episodes where it holds (else all
    per-episode rows as they are). Arrays named episode_* / final_* are per episode, the rest per frame."""
    n_frames = len(arrays["step"])
    out = {}
    _keep_images(arrays, out, frames)
    for name, a in arrays.items():
        if name in out:
            continue
        if name.startswith(("episode_", "final_")):
            if episodes is None:
                out[name] = a.copy()
            elif len(a) != len(episodes):
                raise ValueError(f"array {name!r} has {len(a)} rows, not one per episode ({len(episodes)})")
            else:
                out[name] = a[episodes]
        elif len(a) != n_frames:
            raise ValueError(f"array {name!r} has {len(a)} rows, not one per frame ({n_frames})")
        else:
            out[name] = a[frames]
    return out


def keep_frames(arrays: dict[str, np.ndarray], keep: np.ndarray) -> dict[str, np.ndarray]:
    """A copy with the frames where `keep` (one bool per frame) holds; every episode must keep at
    least one. Arrays named episode_* / final_* are per episode (copied), the rest per frame;
    episode_frame_start / _count / _step_start are re-computed."""
    n_frames = len(arrays["step"])
    starts = arrays["episode_frame_start"].astype(np.int64)
    if keep.shape != (n_frames,):
        raise ValueError(f"keep mask of shape {keep.shape} for {n_frames} frames")
    out = _take(arrays, keep, None)
    counts = np.add.reduceat(keep.astype(np.int64), starts) if len(starts) else starts
    if (counts == 0).any():
        raise ValueError("an episode would keep no frame")
    out["episode_frame_count"] = counts.astype(arrays["episode_frame_count"].dtype)
    out["episode_frame_start"] = (np.cumsum(counts) - counts).astype(arrays["episode_frame_start"].dtype)
    if "episode_step_start" in arrays:
        first = out["episode_frame_start"].astype(np.int64)
        out["episode_step_start"] = out["step"][first].astype(arrays["episode_step_start"].dtype)
    return out


def from_switch(arrays: dict[str, np.ndarray], meta: dict) -> tuple[dict[str, np.ndarray], dict]:
    """A copy keeping only each episode's frames from its last instruction change on (of a
    switch rollout labelled [0, k) source and [k, T) target: the [k, T) part; an episode without
    a change is kept whole). The final_* arrays and dist_to_go_m stay right: the ends do not move."""
    starts, counts = arrays["episode_frame_start"].astype(np.int64), arrays["episode_frame_count"].astype(np.int64)
    tid = arrays["task_id"]
    keep = np.zeros(len(arrays["step"]), bool)
    for s, c in zip(starts, counts):
        change = np.nonzero(tid[s + 1:s + c] != tid[s:s + c - 1])[0]
        keep[s + (change[-1] + 1 if len(change) else 0):s + c] = True
    out = keep_frames(arrays, keep)
    m = dict(meta)
    m["counts"] = dict(meta.get("counts", {}), frames=int(keep.sum()))
    m["filters"] = list(meta.get("filters", [])) + [{"from_switch": True, "frames_in": int(len(keep)),
                                                     "frames_out": int(keep.sum())}]
    return out, m


def keep_episodes(arrays: dict[str, np.ndarray], meta: dict, keep: np.ndarray) -> tuple[dict, dict]:
    """A copy with the episodes where `keep` (one bool per episode) holds, whole: their per-episode
    arrays and meta lists (episode_*), their frames, `episode` re-numbered 0..E-1 in the same order."""
    starts, counts = arrays["episode_frame_start"].astype(np.int64), arrays["episode_frame_count"].astype(np.int64)
    n_ep, n_frames = len(starts), len(arrays["step"])
    if keep.shape != (n_ep,):
        raise ValueError(f"keep mask of shape {keep.shape} for {n_ep} episodes")
    frames = np.repeat(keep, counts)
    if len(frames) != n_frames:
        raise ValueError(f"episode_frame_count sums to {len(frames)}, not the {n_frames} frames")
    out = _take(arrays, frames, keep)
    kept = counts[keep]
    out["episode_frame_start"] = (np.cumsum(kept) - kept).astype(arrays["episode_frame_start"].dtype)
    if "episode" in arrays:
        out["episode"] = np.repeat(np.arange(len(kept)), kept).astype(arrays["episode"].dtype)
    m = dict(meta)
    for name, v in meta.items():
        if name.startswith("episode_") and isinstance(v, list) and len(v) == n_ep:
            m[name] = [x for x, k in zip(v, keep) if k]
    m["counts"] = dict(meta.get("counts", {}), episodes=int(keep.sum()), frames=int(frames.sum()))
    return out, m


def _split(arrays: dict[str, np.ndarray], meta: dict, value: np.ndarray, name: str) -> dict[int, tuple[dict, dict]]:
    """One dataset per distinct per-episode `value`, each its episodes whole; the filter recorded as `name`."""
    parts = {}
    for v in sorted(set(value.tolist())):
        keep = value == v
        out, m = keep_episodes(arrays, meta, keep)
        m["filters"] = list(meta.get("filters", [])) + [{name: int(v), "episodes_in": len(keep),
                                                         "episodes_out": int(keep.sum())}]
        parts[int(v)] = (out, m)
    return parts


def split_by_step_start(arrays: dict[str, np.ndarray], meta: dict) -> dict[int, tuple[dict, dict]]:
    """One dataset per episode_step_start value (an SRBC set after --from-switch: one per switch step k),
    each its episodes whole, so they can be co-trained at different weights (train_bc --data A:w,B:v)."""
    return _split(arrays, meta, arrays["episode_step_start"], "episode_step_start")


def episode_task(arrays: dict[str, np.ndarray]) -> np.ndarray:
    """Each episode's task id: its last frame's (a bridge or an SRBC episode: the switch's target)."""
    counts = arrays["episode_frame_count"].astype(np.int64)
    return arrays["task_id"][arrays["episode_frame_start"].astype(np.int64) + counts - 1]


def split_by_task(arrays: dict[str, np.ndarray], meta: dict) -> dict[int, tuple[dict, dict]]:
    """One dataset per episode task id (episode_task), each its episodes whole, so that one target's
    bridges can be co-trained at another weight, or left out (train_bc --data A:w,B:v)."""
    return _split(arrays, meta, episode_task(arrays), "episode_task_id")


def fastest(arrays: dict[str, np.ndarray], meta: dict, quantile: float = 0.5) -> tuple[dict, dict]:
    """The episodes no longer (in frames) than the `quantile` of the episodes of their task, whole; an
    episode's task is its last frame's (an SRBC set: the switch's target), so each target keeps its fastest."""
    counts = arrays["episode_frame_count"].astype(np.int64)
    task = episode_task(arrays)
    keep = np.zeros(len(counts), bool)
    for t in np.unique(task):
        of_t = task == t
        keep |= of_t & (counts <= np.quantile(counts[of_t], quantile))
    out, m = keep_episodes(arrays, meta, keep)
    m["filters"] = list(meta.get("filters", [])) + [{"fastest_quantile_per_task": float(quantile),
                                                     "episodes_in": len(keep), "episodes_out": int(keep.sum())}]
    return out, m


# ---------------------------------------------------------------------------- summary
@dataclass
class Args:
    path: str = ""          # dataset file to summarise (or filter)
    from_switch: str = ""   # write a copy with only each episode's frames from its last instruction change on
    split_step_start: str = ""  # write DIR/kNNN.rsd.zst: one dataset per episode start step NNN (whole episodes)
    split_task: str = ""    # write DIR/tNN.rsd.zst: one dataset per episode task id NN (its last frame's; whole episodes)
    fastest: str = ""       # write a copy with each task's episodes no longer than its --quantile (in frames)
    quantile: float = 0.5   # the --fastest quantile of episode length, per task (0.5: each task's faster half)

    def check(self) -> None:
        import cli
        cli.in_file("path", self.path)
        if self.from_switch:
            cli.out_file("--from-switch", self.from_switch)
        if self.fastest:
            cli.out_file("--fastest", self.fastest)
        cli.in_range("--quantile", self.quantile, 0.0, 1.0)
        if sum(map(bool, (self.from_switch, self.split_step_start, self.split_task, self.fastest))) > 1:
            raise cli.UserError("--from-switch, --split-step-start, --split-task and --fastest: one at a time")


def summary(arrays: dict[str, np.ndarray], meta: dict) -> list[str]:
    lines = [f"format\t{meta.get('format')} v{meta.get('format_version')}"]
    for name in sorted(arrays):
        a = arrays[name]
        lines.append(f"array\t{name}\t{tuple(a.shape)}\t{a.dtype}")
    for cam in cameras(arrays):
        h, w = image(arrays, cam, 0).shape[:2] if len(arrays[f"image_{cam}{IMAGE_OFFSET}"]) > 1 else (0, 0)
        size = int(arrays[f"image_{cam}{IMAGE_BYTES}"].size)
        lines.append(f"camera\t{cam}\t{h}x{w}\t{size} bytes")
    n_ep = len(arrays["episode_id"]) if "episode_id" in arrays else 0
    n_fr = len(arrays["step"]) if "step" in arrays else 0
    lines.append(f"episodes\t{n_ep}")
    lines.append(f"frames\t{n_fr}")
    tasks = meta.get("task_instructions", [])
    if "task_id" in arrays:
        per_task = Counter(arrays["task_id"].tolist())
        for t in sorted(per_task):
            text = tasks[t] if 0 <= t < len(tasks) else ""
            lines.append(f"task\t{t}\t{per_task[t]}\t{text}")
    if meta.get("dropped"):
        lines.append(f"dropped\t{len(meta['dropped'])}")
    return lines


def main(args: Args) -> int:
    try:
        data = Path(args.path).read_bytes()
        arrays, meta = decode(data)
    except (OSError, ValueError) as e:
        raise SystemExit(f"error: {args.path}: {e}") from None
    out = args.from_switch or args.fastest          # one filter at a time (Args.check)
    split = args.split_step_start or args.split_task
    digest = hashlib.sha256(data).hexdigest() if out or split else ""   # recorded by each copy
    if out:
        try:
            arrays, meta = from_switch(arrays, meta) if args.from_switch else fastest(arrays, meta, args.quantile)
        except (KeyError, ValueError, IndexError) as e:
            raise SystemExit(f"error: {args.path}: cannot filter: {e}") from None
        meta["filters"][-1]["input_sha256"] = digest
        save(out, arrays, meta)
    print("\n".join(summary(arrays, meta)))
    if split:
        by, name = (split_by_step_start, "k{:03d}") if args.split_step_start else (split_by_task, "t{:02d}")
        try:
            parts = by(arrays, meta)
        except (KeyError, ValueError, IndexError) as e:
            raise SystemExit(f"error: {args.path}: cannot split: {e}") from None
        Path(split).mkdir(parents=True, exist_ok=True)
        for k, (a, m) in parts.items():
            m["filters"][-1]["input_sha256"] = digest
            path = str(Path(split) / (name.format(k) + SUFFIX))
            save(path, a, m)
            print(f"split\t{k}\t{path}\t{len(a['episode_id'])} episodes\t{len(a['step'])} frames")
    return 0


if __name__ == "__main__":
    import cli
    import argparse
    p = cli.ArgParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)   # one-line errors
    p.add_argument("path", help="dataset file (" + SUFFIX + ")")
    p.add_argument("--from-switch", default="", metavar="OUT",
                   help="write OUT: only each episode's frames from its last instruction change on "
                   "(default: none, only the summary)")
    p.add_argument("--split-step-start", default="", metavar="DIR",
                   help="write DIR/kNNN.rsd.zst: the episodes starting at step NNN, one file per start step "
                   "(an SRBC set after --from-switch: one per switch step; default: none)")
    p.add_argument("--split-task", default="", metavar="DIR",
                   help="write DIR/tNN.rsd.zst: the episodes of task id NN (an episode's last frame's: a bridge's "
                   "or SRBC episode's target), one file per task (default: none)")
    p.add_argument("--fastest", default="", metavar="OUT",
                   help="write OUT: per task (an episode's last frame's), the episodes no longer than the task's "
                   "--quantile of episode length in frames (default: none)")
    p.add_argument("--quantile", type=float, default=0.5,
                   help="the --fastest quantile, per task (default: 0.5, each task's faster half)")
    sys.exit(main(cli.check_args(Args(**vars(p.parse_args())))))
