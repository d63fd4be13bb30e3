"""Provenance: the summary names the policy that answered (checkpoint, weights sha256, settings, code);
an out/ of one policy refuses a resume with another; two policies on one bus stop the evaluation."""
import json
import subprocess
import sys

import pytest
from conftest import ROOT, bus_url, sim_daemon

import cli
import compare_policies
import evaluate
import procs
from cli import UserError

BASE, OTHER = str(ROOT / "ckpt" / "base" / "policy"), str(ROOT / "ckpt" / "resteer" / "policy")
SMALL = dict(single_task=1, targets="3", step_limit=30, discover_s=2.5)   # one short rollout


def start_policy(url, ckpt, log, policy_id="policy"):
    log = open(log, "w")
    p = procs.start_policy(url, ckpt, extra=["--policy-id", policy_id], stdout=subprocess.DEVNULL, stderr=log)
    compare_policies.wait_policy(p, __import__("pathlib").Path(log.name))
    return p


def stop(*ps):
    for p in ps:
        procs.stop(p, kill=True)


def test_summary_records_the_policy_and_refuses_another_one(tmp_path):
    url = bus_url()
    out = tmp_path / "eval"
    with sim_daemon(url, "--envs", 2, sim_id="s1"):
        pol = start_policy(url, BASE, tmp_path / "base.log")
        try:
            assert evaluate.main(evaluate.Args(out=str(out), lcm_url=url, **SMALL)) == 0
        finally:
            stop(pol)
        s = json.loads((out / "summary.json").read_text())
        prov = s["provenance"]
        p = prov["policy"]
        assert p["weights_sha256"] == cli.weights_sha256(BASE) == \
            json.loads((ROOT / "ckpt/base/policy/config.json").read_text())["files"]["weights.npz"]
        assert (p["checkpoint"], p["backend"], p["noise_scale"], p["n_execute"], p["seed"], p["answer"]) == \
            (BASE, "local", 0.5, 5, 0, "all")
        assert p["code_commit"] == cli.code_commit() and prov["evaluator_commit"] == cli.code_commit()
        assert prov["sims"] == [{"version": "resteer-sim 0.1.0", "scene": prov["sims"][0]["scene"]}]
        assert (prov["seed"], prov["protocol"], prov["format_version"]) == (0, "single_task", 1)
        assert json.loads((out / "provenance.json").read_text())["sims"]["s1"]["sim_id"] == "s1"

        # the same command with another checkpoint on the bus: one error line naming both
        pol = start_policy(url, OTHER, tmp_path / "other.log")
        try:
            r = subprocess.run([sys.executable, str(ROOT / "tools" / "evaluate.py"), "--out", str(out),
                                "--lcm-url", url, "--single-task", "1", "--targets", "3", "--step-limit", "30",
                                "--discover-s", "2.5"], capture_output=True, text=True, timeout=60)
        finally:
            stop(pol)
        errors = [ln for ln in r.stderr.splitlines() if "error:" in ln]
        assert r.returncode != 0 and len(errors) == 1 and errors[0].startswith("error:"), r.stderr
        assert BASE in errors[0] and OTHER in errors[0] and "use another --out" in errors[0], errors[0]
        assert cli.weights_sha256(BASE) in errors[0] and cli.weights_sha256(OTHER) in errors[0]
        assert json.loads((out / "summary.json").read_text()) == s   # nothing mixed in


def test_two_policies_on_one_bus_stop_the_evaluation(tmp_path):
    url = bus_url()
    with sim_daemon(url, "--envs", 2, sim_id="s1"):
        a = start_policy(url, BASE, tmp_path / "a.log", "pa")
        b = start_policy(url, OTHER, tmp_path / "b.log", "pb")
        try:
            with pytest.raises(UserError, match="two policies answer on the bus") as e:
                evaluate.main(evaluate.Args(out=str(tmp_path / "eval"), lcm_url=url, **SMALL))
            assert BASE in str(e.value) and OTHER in str(e.value)
        finally:
            stop(a, b)
    assert not (tmp_path / "eval" / "summary.json").exists()


def test_a_policy_that_does_not_announce_itself_is_warned_about(tmp_path, capsys):
    url = bus_url()
    with sim_daemon(url, "--envs", 1, sim_id="s1"):
        ex = subprocess.Popen([sys.executable, str(ROOT / "tools" / "expert.py"), "--lcm-url", url],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)   # answers, never announces
        try:
            assert evaluate.main(evaluate.Args(out=str(tmp_path / "eval"), lcm_url=url, **SMALL)) == 0
        finally:
            stop(ex)
    err = capsys.readouterr().err
    assert err.count("no policy announces itself: results cannot be traced to a checkpoint") == 1, err
    assert json.loads((tmp_path / "eval" / "summary.json").read_text())["provenance"]["policy"] is None
