r"""Export a camera dataset (.rsd.zst with images) as a LeRobot dataset directory, for openpi training.

    make lerobot                                                     # .venv-lerobot: lerobot 0.6.1 (+ pyarrow)
    .venv-lerobot/bin/python tools/export_lerobot.py data/demos_cam.rsd.zst --out runs/lerobot/resteer_demos
    .venv-lerobot/bin/python tools/export_lerobot.py IN.rsd.zst --out DIR --format v3.0   # current LeRobot

The features are built from the openpi serve map (tools/openpi_backend.py, --openpi-map, default libero)
so that a model trained on the export is measured through `serve_policy.py --backend openpi` with no
remapping: each map input "observation/K" becomes feature K, computed from the dataset exactly as the
backend computes the request from an observation (camera: the frame's image, flipped and resized with
zero padding as the map says; state: the same sources, e.g. LIBERO's 8-D eef_pos + axis-angle +
gripper_qpos); the dataset's `action` becomes `actions`; the instruction in force in each frame
(meta.task_instructions[task_id]) is the frame's task, so openpi's prompt_from_task gives the prompt.
For the default map these are the keys of openpi's examples/libero/convert_libero_data_to_lerobot.py:
image, wrist_image (uint8 224 x 224 x 3), state (8 float32), actions (7 float32).

--format v2.1 (default): LeRobot's codebase version v2.1, the one openpi's pinned lerobot reads
(data/chunk-000/episode_NNNNNN.parquet, meta/info.json, episodes.jsonl, tasks.jsonl,
episodes_stats.jsonl, stats.json), written here with pyarrow (images as PNG bytes in the parquet,
as LeRobot's "image" dtype stores them); no lerobot import. --format v3.0: the current LeRobot format,
written by the installed lerobot's own LeRobotDataset writer (needs lerobot >= 0.4). Frames: one per
dataset frame, in dataset order; episode_index = the dataset's episode index; timestamp =
frame_index / --fps (default: the scene's control rate, 20 Hz for libero_goal).
stdout: the directory written. Errors (no images, missing camera, existing --out) exit 1.
"""
from __future__ import annotations

import io
import json
import math
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

import numpy as np

import cli
import dataset
from cli import UserError

FORMATS = ("v2.1", "v3.0")
CHUNKS_SIZE = 1000               # LeRobot's DEFAULT_CHUNK_SIZE: episodes per data/chunk-NNN directory
FPS = {"libero_goal": 20, "droid_kitchen": 15}   # control rates (log_to_dataset.CAMERA_HZ)
STATS_SAMPLE = 100               # image stats from at most this many frames per episode (LeRobot samples too)


@dataclass
class Args:
    path: str = ""               # dataset with camera frames (log_to_dataset.py --images)
    out: str = ""                # LeRobot dataset directory to create (must not exist unless --force)
    format: str = "v2.1"         # v2.1 (openpi's pinned lerobot) or v3.0 (current lerobot, via its writer)
    openpi_map: str = "libero"   # serve map the features follow: libero, droid or a JSON file (docs/openpi.md)
    repo_id: str = ""            # LeRobot repo id recorded in the export ("" = resteer/<out dir name>)
    robot_type: str = "panda"
    fps: int = 0                 # frames per second (0 = the scene's control rate)
    force: bool = False          # replace an existing --out

    def check(self) -> None:
        cli.in_file("path", self.path)
        if not self.out:
            raise UserError("--out DIR is required")
        cli.choice("--format", self.format, FORMATS)
        cli.nonneg("--fps", self.fps)
        if Path(self.out).exists() and not self.force:
            raise UserError(f"--out {self.out} exists (use --force to replace it)")


# ---------------------------------------------------------------------------- frames -> features
def frame_obs(a: dict, f: int, prev_action) -> SimpleNamespace:
    """The observation_t fields the map's state sources read, for dataset frame f."""
    return SimpleNamespace(eef_pos=a["eef_pos"][f], eef_quat=a["eef_quat"][f],
                           gripper_opening_m=float(a["gripper_opening_m"][f]),
                           gripper_command=float(a["gripper_command"][f]), joint_pos=a["joint_pos"][f],
                           joint_vel=a["joint_vel"][f], last_action=prev_action)


def resize_with_pad(img: np.ndarray, h: int, w: int) -> np.ndarray:
    """openpi_client.image_tools.resize_with_pad (the backend's resize) when it is installed, else the
    same operation with PIL (bilinear, aspect kept, zero padding centred); identity at the same size."""
    if img.shape[:2] == (h, w):
        return img
    try:
        from openpi_client import image_tools
        return np.asarray(image_tools.resize_with_pad(np.ascontiguousarray(img), h, w), np.uint8)
    except ImportError:
        from PIL import Image
        ih, iw = img.shape[:2]
        ratio = max(iw / w, ih / h)
        rh, rw = int(ih / ratio), int(iw / ratio)
        small = np.asarray(Image.fromarray(img).resize((rw, rh), resample=Image.BILINEAR))
        out = np.zeros((h, w, 3), np.uint8)
        top, left = (h - rh) // 2, (w - rw) // 2
        out[top:top + rh, left:left + rw] = small
        return out


def plan_features(m: dict, a: dict, meta: dict) -> tuple[dict, dict]:
    """(LeRobot features, {feature: map spec}) of the map's inputs (without "prompt"/text) + actions."""
    import openpi_backend as ob
    cams = dataset.cameras(a)
    feats, specs = {}, {}
    for key, spec in m["inputs"].items():
        name = key.split("/", 1)[1] if key.startswith("observation/") else key
        if "text" in spec or "value" in spec:
            continue                   # the prompt: the frame's task (openpi: prompt_from_task)
        if "camera" in spec:
            if spec["camera"] not in cams:
                raise UserError(f"the map's '{key}' needs camera '{spec['camera']}', the dataset has "
                                f"{', '.join(cams) or 'no camera frames (convert with log_to_dataset.py --images)'}")
            h, w = spec["size"]
            feats[name] = {"dtype": "image", "shape": [h, w, 3], "names": ["height", "width", "channel"]}
        else:
            n = len(np.concatenate([ob.STATE[s](frame_obs(a, 0, np.zeros(7))) for s in spec["state"]]))
            feats[name] = {"dtype": "float32", "shape": [n], "names": [name]}
        specs[name] = spec
    feats["actions"] = {"dtype": "float32", "shape": [int(a["action"].shape[1])], "names": ["actions"]}
    return feats, specs


def episode_frames(a: dict, specs: dict, e: int):
    """Yields {feature: value} for each frame of episode e (images uint8 H x W x 3)."""
    import openpi_backend as ob
    s0, n = int(a["episode_frame_start"][e]), int(a["episode_frame_count"][e])
    prev = np.zeros(a["action"].shape[1], np.float32)
    for f in range(s0, s0 + n):
        o = frame_obs(a, f, prev)
        row = {}
        for name, spec in specs.items():
            if "camera" in spec:
                img = ob.FLIPS[spec["flip"]](dataset.image(a, spec["camera"], f))
                row[name] = np.ascontiguousarray(resize_with_pad(np.ascontiguousarray(img), *spec["size"]), np.uint8)
            else:
                v = np.concatenate([ob.STATE[s](o) for s in spec["state"]]).astype(np.float32)
                if not np.isfinite(v).all():
                    raise UserError(f"frame {f}: non-finite state for '{name}'")
                row[name] = v
        row["actions"] = a["action"][f].astype(np.float32)
        prev = a["action"][f]
        yield f, row


def png_bytes(img: np.ndarray) -> bytes:
    from PIL import Image
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG")
    return buf.getvalue()


# ---------------------------------------------------------------------------- stats (LeRobot's)
def feature_stats(x: np.ndarray, image: bool) -> dict:
    """min/max/mean/std/count as LeRobot's compute_episode_stats: vectors per dimension; images per
    channel in [0, 1], shape (3, 1, 1)."""
    if image:
        x = x.astype(np.float64) / 255.0                              # (n, h, w, 3)
        red = lambda fn: fn(x, axis=(0, 1, 2)).reshape(3, 1, 1)       # noqa: E731
        st = {"min": red(np.min), "max": red(np.max), "mean": red(np.mean), "std": red(np.std)}
    else:
        x = x.astype(np.float64).reshape(len(x), -1)
        st = {"min": x.min(0), "max": x.max(0), "mean": x.mean(0), "std": x.std(0)}
    st = {k: v.tolist() for k, v in st.items()}
    st["count"] = [int(len(x))]
    return st


def aggregate_stats(per_ep: list[dict]) -> dict:
    """LeRobot's aggregate_stats: count-weighted means and pooled variances."""
    out = {}
    for key in per_ep[0]:
        c = np.array([s[key]["count"][0] for s in per_ep], np.float64)
        mean = np.array([s[key]["mean"] for s in per_ep], np.float64)
        var = np.array([s[key]["std"] for s in per_ep], np.float64) ** 2
        w = c.reshape(-1, *([1] * (mean.ndim - 1)))
        tot = (mean * w).sum(0) / c.sum()
        v = ((var + (mean - tot) ** 2) * w).sum(0) / c.sum()
        out[key] = {"min": np.min([s[key]["min"] for s in per_ep], axis=0).tolist(),
                    "max": np.max([s[key]["max"] for s in per_ep], axis=0).tolist(),
                    "mean": tot.tolist(), "std": np.sqrt(v).tolist(), "count": [int(c.sum())]}
    return out


# ---------------------------------------------------------------------------- v2.1 (pyarrow)
def hf_features(feats: dict) -> dict:
    """The Hugging Face `datasets` features JSON of the parquet files (schema metadata "huggingface"),
    in the datasets 2.x/3.x spelling (Sequence) that openpi's pinned lerobot / datasets read."""
    out = {}
    for k, ft in feats.items():
        if ft["dtype"] == "image":
            out[k] = {"_type": "Image"}
        elif ft["shape"] == [1]:
            out[k] = {"dtype": ft["dtype"], "_type": "Value"}
        else:
            out[k] = {"feature": {"dtype": ft["dtype"], "_type": "Value"}, "length": ft["shape"][0],
                      "_type": "Sequence"}
    return out


DEFAULT_FEATURES = {"timestamp": "float32", "frame_index": "int64", "episode_index": "int64",
                    "index": "int64", "task_index": "int64"}


def write_v21(a: dict, meta: dict, feats: dict, specs: dict, out: Path, args: Args, fps: int) -> dict:
    import pyarrow as pa
    import pyarrow.parquet as pq
    texts = meta.get("task_instructions", [])
    tid = a["task_id"].astype(np.int64)
    tasks: list[str] = []                       # LeRobot task index = order of first use
    for t in tid:
        text = texts[t] if 0 <= t < len(texts) else ""
        if not text:
            raise UserError(f"frames with task id {t} have no instruction text (meta.task_instructions)")
        if text not in tasks:
            tasks.append(text)
    all_feats = dict(feats, **{k: {"dtype": d, "shape": [1], "names": None} for k, d in DEFAULT_FEATURES.items()})
    hf = json.dumps({"info": {"features": hf_features(all_feats)}})
    n_ep = len(a["episode_id"])
    (out / "meta").mkdir(parents=True)
    episodes, ep_stats, index = [], [], 0
    for e in range(n_ep):
        cols: dict[str, list] = {k: [] for k in all_feats}
        sample_imgs: dict[str, list] = {k: [] for k in feats if feats[k]["dtype"] == "image"}
        n = int(a["episode_frame_count"][e])
        every = max(1, math.ceil(n / STATS_SAMPLE))
        for i, (f, row) in enumerate(episode_frames(a, specs, e)):
            for k, v in row.items():
                if feats[k]["dtype"] == "image":
                    cols[k].append({"bytes": png_bytes(v), "path": None})
                    if i % every == 0:
                        sample_imgs[k].append(v)
                else:
                    cols[k].append(v)
            cols["timestamp"].append(np.float32(i / fps))
            cols["frame_index"].append(i)
            cols["episode_index"].append(e)
            cols["index"].append(index)
            cols["task_index"].append(tasks.index(texts[tid[f]]))
            index += 1
        ep_tasks = list(dict.fromkeys(texts[t] for t in tid[int(a["episode_frame_start"][e]):][:n]))
        arrays, fields = [], []
        for k, ft in all_feats.items():
            if ft["dtype"] == "image":
                typ = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
                arrays.append(pa.array(cols[k], typ))
            elif k in DEFAULT_FEATURES:
                typ = pa.float32() if ft["dtype"] == "float32" else pa.int64()
                arrays.append(pa.array(cols[k], typ))
            else:
                typ = pa.list_(pa.float32(), ft["shape"][0])     # fixed size, as datasets writes Sequence(length=n)
                arrays.append(pa.array([np.asarray(v, np.float32) for v in cols[k]], typ))
            fields.append(pa.field(k, typ))
        table = pa.Table.from_arrays(arrays, schema=pa.schema(fields, metadata={"huggingface": hf}))
        path = out / f"data/chunk-{e // CHUNKS_SIZE:03d}/episode_{e:06d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, path)
        st = {}
        for k, ft in all_feats.items():
            if ft["dtype"] == "image":
                st[k] = feature_stats(np.stack(sample_imgs[k]), image=True)
            else:
                st[k] = feature_stats(np.asarray(cols[k]), image=False)
        episodes.append({"episode_index": e, "tasks": ep_tasks, "length": n})
        ep_stats.append({"episode_index": e, "stats": st})
    info = {"codebase_version": "v2.1", "robot_type": args.robot_type, "total_episodes": n_ep,
            "total_frames": index, "total_tasks": len(tasks), "total_videos": 0,
            "total_chunks": (n_ep - 1) // CHUNKS_SIZE + 1, "chunks_size": CHUNKS_SIZE, "fps": fps,
            "splits": {"train": f"0:{n_ep}"},
            "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
            "video_path": None, "features": all_feats}
    (out / "meta/info.json").write_text(json.dumps(info, indent=4) + "\n")
    jl = lambda rows: "".join(json.dumps(r) + "\n" for r in rows)   # noqa: E731
    (out / "meta/episodes.jsonl").write_text(jl(episodes))
    (out / "meta/tasks.jsonl").write_text(jl({"task_index": i, "task": t} for i, t in enumerate(tasks)))
    (out / "meta/episodes_stats.jsonl").write_text(jl(ep_stats))
    (out / "meta/stats.json").write_text(json.dumps(aggregate_stats([s["stats"] for s in ep_stats]), indent=4) + "\n")
    return {"episodes": n_ep, "frames": index, "tasks": tasks}


# ---------------------------------------------------------------------------- v3.0 (lerobot's writer)
def write_v30(a: dict, meta: dict, feats: dict, specs: dict, out: Path, args: Args, fps: int) -> dict:
    try:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset
    except ImportError as e:
        raise UserError(f"--format v3.0 needs lerobot >= 0.4 (make lerobot; run with .venv-lerobot/bin/python): {e}") from None
    texts = meta.get("task_instructions", [])
    tid = a["task_id"].astype(np.int64)
    ds = LeRobotDataset.create(repo_id=args.repo_id, fps=fps, root=out, robot_type=args.robot_type,
                               features={k: dict(v, shape=tuple(v["shape"])) for k, v in feats.items()},
                               use_videos=False, image_writer_threads=2)
    n = 0
    for e in range(len(a["episode_id"])):
        for f, row in episode_frames(a, specs, e):
            ds.add_frame(dict(row, task=texts[tid[f]]))
            n += 1
        ds.save_episode()
    ds.finalize()
    return {"episodes": len(a["episode_id"]), "frames": n, "tasks": sorted({texts[t] for t in tid})}


def main(args: Args) -> int:
    import openpi_backend as ob
    try:
        a, meta = dataset.load(args.path)
    except (OSError, ValueError) as e:
        raise UserError(f"{args.path}: {e}") from None
    if not dataset.cameras(a):
        raise UserError(f"{args.path} holds no camera frames: record with --cameras and convert with "
                        "log_to_dataset.py --images")
    m = ob.load_map(args.openpi_map)
    feats, specs = plan_features(m, a, meta)
    fps = args.fps or FPS.get(meta.get("scene", ""), 20)
    out = Path(args.out)
    args.repo_id = args.repo_id or f"resteer/{out.name}"
    if out.exists():
        shutil.rmtree(out)
    tmp = out.with_name(out.name + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.parent.mkdir(parents=True, exist_ok=True)
    try:
        r = (write_v21 if args.format == "v2.1" else write_v30)(a, meta, feats, specs, tmp, args, fps)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    tmp.rename(out)
    print(f"export_lerobot: {r['episodes']} episodes, {r['frames']} frames, {len(r['tasks'])} tasks, "
          f"LeRobot {args.format}, features {', '.join(feats)} -> {out}", file=sys.stderr)
    print(out)
    return 0


if __name__ == "__main__":
    import argparse
    p = cli.ArgParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("path", help="dataset with camera frames (.rsd.zst from log_to_dataset.py --images)")
    p.add_argument("--out", required=True, help="LeRobot dataset directory to create (required)")
    p.add_argument("--format", choices=FORMATS, default="v2.1",
                   help="v2.1: openpi's pinned lerobot (default); v3.0: current lerobot, via its own writer")
    p.add_argument("--openpi-map", default="libero", help="serve map the features follow (default: libero)")
    p.add_argument("--repo-id", default="", help="LeRobot repo id (default: resteer/<out dir name>)")
    p.add_argument("--robot-type", default="panda", help="info.json robot_type (default: panda)")
    p.add_argument("--fps", type=int, default=0, help="frames per second (default: the scene's control rate)")
    p.add_argument("--force", action="store_true", help="replace an existing --out (default: refuse)")
    args = cli.check_args(Args(**{k.replace("-", "_"): v for k, v in vars(p.parse_args()).items()}))
    try:
        sys.exit(main(args))
    except UserError as e:
        cli.fail(e, 1)
