"""Steerability of one checkpoint with its grid split into N shards run as Ray tasks, then merged.

    .venv/bin/python tools/ray_eval.py --checkpoint ckpt/base/policy --label base --shards 4 --out runs/ray > table.md
    .venv/bin/python tools/ray_eval.py --address ray-head:6379 --shards 32 --out /shared/runs/ray   # a running cluster

Ray is optional: `make ray` installs it into .venv (without it this tool stops with one error line).

Each shard is one Ray task (num_cpus=1) that runs tools/compare_policies.py --shard I/N --private-port P_I
--out <out>/shard-I as a subprocess: its own private sim daemon and policy process on its own udpm port
(ttl=0, distinct per shard), so shards on one node never hear each other. A shard whose process exits
non-zero (a crash, a killed process, a lost node) raises, and Ray runs it again (--retries); the retry
resumes the shard's own directory (its rollouts.jsonl). When all shards are done, tools/merge_eval.py
joins <out>/shard-*/<label> into <out>/<label> (the summary.json an unsharded compare_policies.py run of
the same grid writes, byte for byte) and stdout gets its table. stderr: one line per shard start, finish
and retry (plus Ray's own warnings and failure reports); each shard's output is in <out>/shard-I/ray_eval.log.
--address "" starts a local Ray instance (--num-cpus); otherwise it joins that cluster. Every node must
see --out, the checkpoint and this repository at the same paths (a shared filesystem) and have the same
.venv and build/ there; with a Ray instance already initialised in the calling process, main() uses it.
"""
from __future__ import annotations

import contextlib
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import cli
from cli import UserError

ROOT = Path(__file__).resolve().parents[1]
PORT_BASE, PORT_SPAN = 7000, 900   # shard I's bus: PORT_BASE + (pid + I) % PORT_SPAN (compare_policies' range)
ATTEMPTS = "ray_attempts.log"      # <out>/shard-I/: one line per attempt ("start HOST PID", "exit CODE")
LOG = "ray_eval.log"               # <out>/shard-I/: the shard's compare_policies.py stderr, all attempts


@dataclass
class Args:
    checkpoint: str = "ckpt/base/policy"   # the policy checkpoint to evaluate
    label: str = "base"            # its label: <out>/shard-I/<label>/ and the merged <out>/<label>/
    shards: int = 2                # number of shards (Ray tasks)
    out: str = "runs/ray"          # output directory, on a filesystem every node sees
    address: str = ""              # Ray cluster address ("" = start a local Ray instance)
    num_cpus: int = 0              # CPUs of the local Ray instance (0 = all of this machine's); one per running shard
    retries: int = 2               # times Ray re-runs a failed shard (it resumes its directory)
    quick: bool = True             # quick grid (else the full protocol)
    single_task: int = 0           # instead of a grid: this many plain rollouts (k = 0) per task
    seed: int = 0                  # evaluation seed (layouts)
    sources: str = "all"           # source tasks (comma list of indices, or all)
    targets: str = "all"           # target tasks (comma list of indices, or all)
    noise_scale: float = -1.0      # policy sampling noise scale (-1: serve_policy.py's default)
    envs: int = 16                 # envs of each shard's private sim daemon
    threads: int = 2               # physics threads of each shard's private sim daemon

    def check(self) -> None:
        cli.checkpoint("--checkpoint", self.checkpoint)
        cli.in_range("--shards", self.shards, 1, PORT_SPAN)   # distinct ports per shard
        cli.in_range("--retries", self.retries, 0, 100)
        cli.in_range("--num-cpus", self.num_cpus, 0, 4096)
        if not self.label or "/" in self.label or "," in self.label or self.label.startswith("shard-"):
            raise UserError(f"--label {self.label!r}: want a plain name (no '/', ',', not shard-*)")
        shard_args(self, 0).check()   # the evaluation settings, as compare_policies.py checks them


def shard_args(args: Args, i: int, port: int = PORT_BASE):
    import compare_policies
    return compare_policies.Args(
        checkpoints=args.checkpoint, labels=args.label, out=str(Path(args.out) / f"shard-{i}"), quick=args.quick,
        single_task=args.single_task, noise_scale=args.noise_scale, envs=args.envs, threads=args.threads,
        seed=args.seed, sources=args.sources, targets=args.targets, shard=f"{i}/{args.shards}", private_port=port)


def command(a) -> list[str]:
    """compare_policies.py's command line for its Args a (every field as a flag)."""
    cmd = [sys.executable, str(ROOT / "tools" / "compare_policies.py")]
    for k, v in vars(a).items():
        flag = "--" + k.replace("_", "-")
        cmd += [flag if v else "--no-" + flag[2:]] if isinstance(v, bool) else [flag, str(v)]
    return cmd


def run_shard(cmd: list[str], shard_dir: str, cwd: str) -> str:
    """The Ray task: one attempt of one shard. Standard library only (pickled by value, so a worker needs
    nothing on its sys.path); raises on a non-zero exit so that Ray retries it."""
    import ctypes
    import signal
    import socket
    import subprocess

    def die_with_worker():   # like procs.py: a killed Ray worker takes the shard along (PR_SET_PDEATHSIG)
        try:
            ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM), 0, 0, 0)
        except (OSError, AttributeError):
            pass
    d = Path(shard_dir)
    d.mkdir(parents=True, exist_ok=True)
    with open(d / ATTEMPTS, "a") as f:
        f.write(f"start {socket.gethostname()} {os.getpid()}\n")
    with open(d / LOG, "a") as log:
        rc = subprocess.run(cmd, cwd=cwd, stdin=subprocess.DEVNULL, stdout=log, stderr=log,
                            preexec_fn=die_with_worker).returncode
    with open(d / ATTEMPTS, "a") as f:
        f.write(f"exit {rc}\n")
    if rc != 0:
        tail = (d / LOG).read_text(errors="replace").strip().splitlines()[-1:]
        raise RuntimeError(f"{d}: compare_policies.py exited {rc}: {' '.join(tail)}")
    return socket.gethostname()


def attempts(shard_dir: Path) -> list[list[str]]:
    try:
        return [line.split() for line in (shard_dir / ATTEMPTS).read_text().splitlines() if line.strip()]
    except OSError:
        return []


def wait_all(ray, refs: dict, dirs: list[Path], retries: int) -> None:
    """Until every shard's task is done; one stderr line per attempt started, failed or finished (the
    attempts are read from the shards' ATTEMPTS files). UserError when a shard has no retries left."""
    n, seen, t0 = len(dirs), [0] * len(dirs), time.time()
    while refs:
        done, _ = ray.wait(list(refs), num_returns=1, timeout=0.5)
        for i in sorted(refs.values()):
            lines = attempts(dirs[i])
            for j in range(seen[i], len(lines)):
                ev, nth = lines[j], sum(e[0] == "start" for e in lines[:j + 1])
                if ev[0] == "start":
                    print(f"ray_eval: shard {i}/{n} started (attempt {nth}, host {ev[1]}, {dirs[i]})", file=sys.stderr)
                elif ev[1] != "0":
                    print(f"ray_eval: shard {i}/{n} failed (exit {ev[1]}, attempt {nth}): "
                          + ("Ray retries it" if nth <= retries else "no retries left"), file=sys.stderr)
            seen[i] = len(lines)
        for ref in done:
            i = refs.pop(ref)
            try:
                ray.get(ref)
            except ray.exceptions.RayError as e:
                for r in refs:
                    ray.cancel(r, force=True)
                msg = str(getattr(e, "cause", None) or e).strip().splitlines()
                raise UserError(f"shard {i}/{n} failed after {retries} retries: {msg[-1] if msg else e} "
                                f"(see {dirs[i] / LOG})") from None
            print(f"ray_eval: shard {i}/{n} finished ({time.time() - t0:.0f} s)", file=sys.stderr)


def main(args: Args) -> int:
    try:
        import ray
        from ray import cloudpickle
    except ImportError:
        raise UserError("ray is not installed: run make ray (installs it into .venv)") from None
    import merge_eval
    n, out = args.shards, Path(args.out).resolve()
    dirs = [out / f"shard-{i}" for i in range(n)]
    cmds = []
    for i in range(n):   # the checkpoint as given (the summary's provenance names it), relative to our cwd
        a = shard_args(args, i, PORT_BASE + (os.getpid() + i) % PORT_SPAN)
        a.out = str(dirs[i])
        cmds.append(command(a))
    for d in dirs:   # attempts of an earlier invocation are not this one's
        d.mkdir(parents=True, exist_ok=True)
        (d / ATTEMPTS).unlink(missing_ok=True)
    own = not ray.is_initialized()
    # Ray prints task failures ("(raylet) Task ... will be retried") on the driver's stdout: stdout is only the table
    with contextlib.redirect_stdout(sys.stderr):
        if own:
            kw = {"address": args.address} if args.address else {"num_cpus": args.num_cpus or None}
            ray.init(**kw, include_dashboard=False, log_to_driver=False, configure_logging=False)
        try:
            cloudpickle.register_pickle_by_value(sys.modules[run_shard.__module__])
            task = ray.remote(num_cpus=1, max_retries=args.retries, retry_exceptions=True)(run_shard)
            wait_all(ray, {task.remote(cmds[i], str(dirs[i]), os.getcwd()): i for i in range(n)}, dirs, args.retries)
        finally:
            if own:
                ray.shutdown()
    return merge_eval.main(merge_eval.Args([str(d / args.label) for d in dirs], str(out / args.label)))


if __name__ == "__main__":
    from cli import run
    run(main, Args, __doc__)
