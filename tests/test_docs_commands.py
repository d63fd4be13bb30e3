"""The commands in README.md and docs/*.md work on a fresh clone: every repository file they read
exists (or is made by an earlier command of the same block), every tool they name answers --help,
and README's commands that take under a minute run on this checkout (the others are listed with why)."""
import json
import os
import re
import select
import shlex
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

import pytest
from conftest import TASKS, bus_url

import procs
from simbus import INSTRUCTION, Bus, SimClient

from resteer import instruction_t

ROOT = Path(__file__).resolve().parent.parent
# results.md and performance.md are records of how each number was made, with the intermediate
# datasets of those runs (not bundled): their commands are checked for the tools they name only
RECORDS = {"results.md", "performance.md"}
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
PATH = re.compile(r"(?<![\w/.-])((?:data|ckpt|docs|tools|bench|sim|tests|lcmtypes|policy)/[\w./*{},-]*[\w*}])")
# flags whose value is a file or directory the command writes
OUT_FLAGS = {"--out", "-f", "--record", "--from-switch", "--split-step-start", "--plot", "--write", "--out-dir", "--save", "-o"}
SHELL_WORDS = {"&", "&&", "|", ";", ">", "2>", ">>"}


def blocks(path: Path):
    """(line number, [command lines]) of every fenced code block, continuation lines joined."""
    text, out, cur, start, fenced = path.read_text().splitlines(), [], [], 0, False
    for n, line in enumerate(text, 1):
        if line.strip().startswith("```"):
            if fenced:
                out.append((start, cur))
            fenced, cur, start = not fenced, [], n
            continue
        if fenced:
            if cur and cur[-1].endswith("\\"):
                cur[-1] = cur[-1][:-1] + " " + line.strip()
            else:
                cur.append(line)
    return out


def commands():
    for doc in DOCS:
        for start, lines in blocks(doc):
            made: set[str] = set()
            for line in lines:
                code = line.split(" #")[0].strip()
                if not code or code.startswith(("#", "{", "[", "|", "<")):
                    continue
                yield doc, start, code, made


def words(code: str) -> list[str]:
    try:
        return shlex.split(code, comments=True)
    except ValueError:
        return code.split()


def read_paths(code: str, made: set) -> list[str]:
    """Repository paths a command reads (not those it writes); adds what it writes to `made`."""
    ws, reads = words(code), []
    for i, w in enumerate(ws):
        for p in (PATH.findall(part.split(":")[0]) for part in w.split(",")):
            p = p[0] if p else None
            if p is None:
                continue
            prev = ws[i - 1] if i else ""
            if prev in OUT_FLAGS or prev in (">", "2>", ">>") or w.startswith(("--out=", "--record=")):
                made.add(p.rstrip("/"))
            elif not any(p == m or p.startswith(m + "/") or p.startswith(m + ".") for m in made):
                reads.append(p)
    return reads


def exists(p: str) -> bool:
    if "{" in p:   # a brace list: every alternative
        head, rest = p.split("{", 1)
        alts, tail = rest.split("}", 1)
        return all(exists(head + a + tail) for a in alts.split(","))
    if "*" in p:
        return any(ROOT.glob(p))
    return (ROOT / p).exists() or (ROOT / p.rstrip(".")).exists()


def test_every_file_a_documented_command_reads_exists():
    missing = []
    for doc, start, code, made in commands():
        if doc.name in RECORDS:
            continue
        for p in read_paths(code, made):
            if not exists(p):
                missing.append(f"{doc.relative_to(ROOT)}:{start}: {p}   ({code[:90]})")
    assert not missing, "\n".join(missing)


def documented_tools() -> list[str]:
    tools = set()
    for doc, start, code, made in commands():
        for w in words(code):
            if re.fullmatch(r"tools/\w+\.py|bench/\w+\.py", w) or w == "build/resteer-sim":
                tools.add(w)
    return sorted(tools)


@pytest.mark.parametrize("tool", documented_tools())
def test_every_documented_tool_answers_help(tool):
    argv = [str(ROOT / tool)] if tool.startswith("build/") else [sys.executable, str(ROOT / tool)]
    r = subprocess.run([*argv, "--help"], capture_output=True, text=True, timeout=30, cwd=ROOT)
    assert r.returncode == 0 and len(r.stdout + r.stderr) > 100, (tool, r.stderr[-500:])


# ------------------------------------------------------------------ README's commands, run on this checkout
# A fresh clone runs every README command that takes under a minute: the ones in RUN are run below (outputs
# in tmp_path, sims and policies on a private bus, placeholder inputs replaced by bundled files); the
# others are in SLOW with the reason they are not. A command added to README must be put in one of them.
README = ROOT / "README.md"
SLOW = {
    "make demo": "~8 min: the quick steerability protocol for three checkpoints",
    "make test": "~7 min: the whole test suite",
    "make resteer": "~6 min: the ReSteer loop's quick preset (tests/test_resteer_loop.py runs the smoke preset)",
    "make resteer-full": "~3 h: the ReSteer loop at paper scale",
    ".venv/bin/python tools/resteer_loop.py --preset smoke --out runs/resteer_smoke":
        "~1 min; tests/test_resteer_loop.py runs it",
    ".venv/bin/python tools/collect_demos.py --per-task 50 --out data/demos":
        "500 scripted episodes, minutes (tests/test_demos.py collects a few)",
    ".venv/bin/python tools/train_bc.py --data data/demos.rsd.zst --out ckpt/base":
        "training, tens of minutes (tests/test_policy.py trains a tiny one)",
    ".venv/bin/python tools/evaluate.py --quick --out results/base":
        "the quick protocol, minutes of rollouts (tests/test_evaluate.py runs a tiny one)",
    ".venv/bin/python tools/serve_policy.py --backend openpi --host gpu-box --openpi-map droid":
        "needs an openpi policy server on a GPU host (tests/test_openpi.py fakes one)",
    ".venv/bin/python tools/inject.py --schedule docs/droid_chain.json --env 0 &":
        "a chained long-horizon droid_kitchen episode (tests/test_droid_kitchen.py, tests/test_inject.py)",
    ".venv/bin/python tools/inject.py --interactive": "a person types (tests/test_inject.py drives it through tmux)",
    ".venv/bin/python tools/compare_policies.py --checkpoints ckpt/base/policy --labels base --shard 0/2 "
    "--private-port 7101 --out runs/shards/s0 &": "half the quick protocol, ~2 min (tests/test_shards.py runs tiny shards)",
    ".venv/bin/python tools/compare_policies.py --checkpoints ckpt/base/policy --labels base --shard 1/2 "
    "--private-port 7102 --out runs/shards/s1": "half the quick protocol, ~2 min (tests/test_shards.py runs tiny shards)",
    ".venv/bin/python tools/merge_eval.py runs/shards/s0/base runs/shards/s1/base --out runs/merged/base":
        "needs the two shards above (tests/test_shards.py merges tiny ones)",
    "make ray && .venv/bin/python tools/ray_eval.py --checkpoint ckpt/base/policy --label base --shards 2 --out runs/ray":
        "installs Ray, then the quick protocol in 2 Ray tasks (tests/test_ray.py runs a tiny grid)",
}
RUN = {   # README command -> the scenario below that runs it
    "build/resteer-sim --help": "sims",
    "build/resteer-sim --envs 8 --threads 2 &": "sims",
    "build/resteer-sim --realtime-hz 20 --cameras agentview,wrist --camera-hz 10 &": "sims",
    "build/resteer-sim --lcm-url 'udpm://239.255.76.67:7667?ttl=1' --sim-id lab-sim-1": "sims",
    "build/resteer-sim --scene droid_kitchen --cameras exterior_1_left,exterior_2_left,wrist --camera-hz 15 &": "sims",
    "build/resteer-sim --cameras agentview,wrist --camera-hz 10 --camera-size 192 --jpeg-quality 0 &": "record",
    ".venv/bin/python tools/log_to_dataset.py data/demos --out data/demos.rsd.zst": "offline",
    ".venv/bin/python tools/dataset.py data/demos.rsd.zst": "offline",
    ".venv/bin/python tools/steer_scores.py results/base/summary.json results/other/summary.json": "offline",
    ".venv/bin/python tools/cmi.py --log data/demos/open_middle_drawer/000000.lcmlog.zst "
    "--checkpoint ckpt/base/policy --out results/cmi": "offline",
    ".venv/bin/python tools/serve_policy.py --checkpoint ckpt/droid/policy": "policies",
    ".venv/bin/python tools/serve_policy.py --checkpoint ckpt/base/policy &": "policies",
    ".venv/bin/python tools/expert.py &": "steer",
    '.venv/bin/python tools/inject.py "put the bowl on the plate" --env 0 --at-step 40': "steer",
    ".venv/bin/python tools/inject.py --schedule chain.json --env 0": "steer",
    '.venv/bin/python tools/record_episode.py --seed 3 --switch-step 40 --switch-to "put the bowl on the stove" '
    "--stop-on-success --out runs/bowl.lcmlog.zst": "record",
    ".venv/bin/python tools/render_episode.py --log runs/bowl.lcmlog.zst "
    "--out docs/figures/expert_bowl_plate_to_stove.gif": "record",
    ".venv/bin/python tools/render_episode.py --log base.lcmlog.zst --side-by-side resteer.lcmlog.zst "
    "--labels base,ReSteer --out cmp.gif": "record",
}


def readme_commands() -> list[str]:
    """README's command lines (`.venv/bin/python tools/...`, `build/...`, `make ...`), comment dropped,
    whitespace collapsed, each once."""
    out = []
    for start, lines in blocks(README):
        for line in lines:
            code = " ".join(line.split(" #")[0].split())
            if code.startswith((".venv/bin/python tools/", "build/", "make ")) and code not in out:
                out.append(code)
    return out


def test_every_readme_command_is_run_or_slow():
    cmds = readme_commands()
    assert len(cmds) >= 20
    unclassified = [c for c in cmds if c not in RUN and c not in SLOW]
    stale = [c for c in [*RUN, *SLOW] if c not in cmds]
    assert not unclassified, "README commands neither run here (RUN) nor SLOW with a reason:\n" + "\n".join(unclassified)
    assert not stale, "RUN / SLOW entries no longer in README.md:\n" + "\n".join(stale)
    assert not set(RUN) & set(SLOW) and all(SLOW.values())


def argv_of(cmd: str, subs: dict | None = None, **opts) -> list[str]:
    """The README command's argv: words replaced by subs, --flag values set (appended if absent)."""
    argv = [(subs or {}).get(w, w) for w in words(cmd) if w != "&"]
    for k, v in opts.items():
        flag = "--" + k.replace("_", "-")
        if flag in argv:
            argv[argv.index(flag) + 1] = str(v)
        else:
            argv += [flag, str(v)]
    return argv


def ran(cmd: str, subs: dict | None = None, timeout: float = 30, **opts) -> subprocess.CompletedProcess:
    """Run the README command to completion; it must exit 0."""
    assert RUN.get(cmd), cmd
    r = subprocess.run(argv_of(cmd, subs, **opts), cwd=ROOT, capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, (cmd, r.stderr[-1500:])
    return r


@contextmanager
def started(cmd: str, subs: dict | None = None, **opts):
    """A README command that keeps running (a daemon, the expert, a policy process): yields its Popen
    (stderr in a temp file, .stderr_path), killed afterwards."""
    assert RUN.get(cmd), cmd
    err = tempfile.NamedTemporaryFile("w", suffix=".stderr", delete=False)
    p = subprocess.Popen(argv_of(cmd, subs, **opts), cwd=ROOT, stdout=subprocess.DEVNULL, stderr=err)
    p.stderr_path = Path(err.name)
    try:
        yield p
    finally:
        procs.stop(p, kill=True)
        err.close()
        os.unlink(err.name)


def sim_client(url: str, sim_id: str, p: subprocess.Popen):
    c = SimClient(Bus(url), sim_id)
    try:
        c.wait_info()
    except Exception:
        raise AssertionError(f"no heartbeat from {sim_id}: {p.stderr_path.read_text()[-800:]}") from None
    return c


def wait_line(p: subprocess.Popen, start: str, timeout_s: float = 20) -> str:
    r, _, _ = select.select([p.stderr], [], [], timeout_s)
    line = p.stderr.readline() if r else ""
    assert line.startswith(start), (start, line)
    return line


def scenario_sims(tmp_path):
    """Every README daemon line starts and sends its heartbeat (on a private bus), --help answers."""
    r = ran("build/resteer-sim --help")
    assert "--envs" in r.stdout + r.stderr
    for cmd in [c for c, s in RUN.items() if s == "sims" and "--help" not in c]:
        ws = words(cmd)
        sim_id = ws[ws.index("--sim-id") + 1] if "--sim-id" in ws else "readme-sim"
        url = bus_url()
        with started(cmd, lcm_url=url, sim_id=sim_id) as p:
            info = sim_client(url, sim_id, p).info
            assert p.poll() is None, p.stderr_path.read_text()
        scene = ws[ws.index("--scene") + 1] if "--scene" in ws else "libero_goal"
        assert info.scene == scene and info.n_envs == (int(ws[ws.index("--envs") + 1]) if "--envs" in ws else 1)


def scenario_offline(tmp_path):
    """The dataset, scores and CMI commands, outputs in tmp_path."""
    ds = str(tmp_path / "demos.rsd.zst")
    r = ran(".venv/bin/python tools/log_to_dataset.py data/demos --out data/demos.rsd.zst", out=ds)
    assert "28 episodes" in r.stderr, r.stderr
    r = ran(".venv/bin/python tools/dataset.py data/demos.rsd.zst", {"data/demos.rsd.zst": ds})
    assert "resteer-dataset" in r.stdout
    # results/*/summary.json are evaluate.py's (SLOW): the committed quick-protocol summaries instead
    quick = ROOT / "docs" / "results" / "quick"
    r = ran(".venv/bin/python tools/steer_scores.py results/base/summary.json results/other/summary.json",
            {"results/base/summary.json": str(quick / "base" / "summary.json"),
             "results/other/summary.json": str(quick / "ReSteer" / "summary.json")})
    assert "steerability" in r.stdout
    # README's log is one of the demo logs the clone bundles
    ran(".venv/bin/python tools/cmi.py --log data/demos/open_middle_drawer/000000.lcmlog.zst "
        "--checkpoint ckpt/base/policy --out results/cmi", out=tmp_path / "cmi", timeout=60)
    assert json.loads((tmp_path / "cmi" / "cmi_summary.json").read_text())


def scenario_policies(tmp_path):
    """Both serve_policy.py checkpoint lines come up serving; the base policy then drives an episode."""
    url = bus_url()
    with started(".venv/bin/python tools/serve_policy.py --checkpoint ckpt/droid/policy", lcm_url=url) as droid, \
            started(".venv/bin/python tools/serve_policy.py --checkpoint ckpt/base/policy &", lcm_url=url,
                    sim_id="readme-sim") as base:
        t_end = time.time() + 50
        while time.time() < t_end and not all("serving" in p.stderr_path.read_text() for p in (droid, base)):
            assert droid.poll() is None and base.poll() is None, \
                droid.stderr_path.read_text()[-800:] + base.stderr_path.read_text()[-800:]
            time.sleep(0.2)
        assert all("serving" in p.stderr_path.read_text() for p in (droid, base))
        with started("build/resteer-sim --envs 8 --threads 2 &", lcm_url=url, sim_id="readme-sim") as s:
            sim = sim_client(url, "readme-sim", s)
            o = sim.reset(0, seed=1, instruction=TASKS[0], step_limit=30)
            sim.wait(lambda: (n := sim.obs.get(0)) and n.episode_id == o.episode_id and n.episode_over,
                     "the base policy to run the episode", 20)


@contextmanager
def piped(argv: list[str]):
    """A README command with its output piped to the test; killed on the way out."""
    p = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        yield p
    finally:
        p.kill()
        p.wait()


def scenario_steer(tmp_path):
    """The expert drives; inject --at-step K and --schedule switch at their steps. Each episode is held at
    its start (lock-step, no policy yet) until the injector has published, then the expert runs it."""
    url, sid = bus_url(), "readme-sim"
    expert = ".venv/bin/python tools/expert.py &"
    inject = '.venv/bin/python tools/inject.py "put the bowl on the plate" --env 0 --at-step 40'
    schedule = ".venv/bin/python tools/inject.py --schedule chain.json --env 0"
    chain = tmp_path / "chain.json"
    chain.write_text(json.dumps([{"instruction": "turn on the stove", "at_step": 30}]))
    with started("build/resteer-sim --envs 8 --threads 2 &", lcm_url=url, sim_id=sid) as s:
        sim = sim_client(url, sid, s)
        sim.reset(0, seed=2, instruction="open the middle drawer of the cabinet", step_limit=50, episode_id=1)
        with piped(argv_of(inject, lcm_url=url)) as p:
            wait_line(p, "inject: waiting for step 40 on readme-sim/0")
            with started(expert, lcm_url=url):
                out, err = p.communicate(timeout=30)
        assert p.returncode == 0, err
        assert [json.loads(x) for x in out.splitlines()] == [
            dict(sim_id=sid, env=0, step=40, instruction="put the bowl on the plate")]
        sent = []
        sim.bus.subscribe(INSTRUCTION, instruction_t, lambda ch, m: sent.append(m))
        with piped(argv_of(schedule, {"chain.json": str(chain)}, lcm_url=url, timeout_s=30)) as p:
            wait_line(p, "inject: following readme-sim/0 through")
            sim.reset(0, seed=2, instruction="open the middle drawer of the cabinet", step_limit=50, episode_id=2)
            sim.wait(lambda: sent, "the schedule's instruction", 10)
            with started(expert, lcm_url=url):
                out, err = p.communicate(timeout=30)
        assert p.returncode == 0, err
        fired = [json.loads(x) for x in out.splitlines()]
        assert [(f["entry"], f["step"], f["instruction"]) for f in fired] == [(0, 30, "turn on the stove")]


def scenario_record(tmp_path):
    """Record one switched rollout driven by the expert (cameras on), render it, and side by side."""
    url, log = bus_url(), str(tmp_path / "bowl.lcmlog.zst")
    with started("build/resteer-sim --cameras agentview,wrist --camera-hz 10 --camera-size 192 --jpeg-quality 0 &",
                 lcm_url=url, sim_id="readme-sim") as s, started(".venv/bin/python tools/expert.py &", lcm_url=url):
        sim_client(url, "readme-sim", s)
        r = ran('.venv/bin/python tools/record_episode.py --seed 3 --switch-step 40 --switch-to '
                '"put the bowl on the stove" --stop-on-success --out runs/bowl.lcmlog.zst', out=log, lcm_url=url,
                timeout=40)
    assert Path(log).stat().st_size > 0, r.stderr
    ran(".venv/bin/python tools/render_episode.py --log runs/bowl.lcmlog.zst "
        "--out docs/figures/expert_bowl_plate_to_stove.gif", {"runs/bowl.lcmlog.zst": log},
        out=tmp_path / "one.gif", timeout=40)
    # base.lcmlog.zst / resteer.lcmlog.zst stand for two recorded episodes: the one just recorded, twice
    ran(".venv/bin/python tools/render_episode.py --log base.lcmlog.zst --side-by-side resteer.lcmlog.zst "
        "--labels base,ReSteer --out cmp.gif", {"base.lcmlog.zst": log, "resteer.lcmlog.zst": log},
        out=tmp_path / "cmp.gif", timeout=40)
    assert all((tmp_path / g).read_bytes()[:6] == b"GIF89a" for g in ("one.gif", "cmp.gif"))


SCENARIOS = {"sims": scenario_sims, "offline": scenario_offline, "policies": scenario_policies,
             "steer": scenario_steer, "record": scenario_record}


@pytest.mark.parametrize("scenario", sorted(set(RUN.values())))
def test_cheap_readme_commands_run(scenario, tmp_path):
    SCENARIOS[scenario](tmp_path)
