"""Two hosts on one machine: a second network namespace joined to ours by a veth
pair, a sim daemon on each side, one evaluation served by both over udpm ttl=1."""
import json
import os
import shutil
import subprocess
import sys
import time

import pytest
from conftest import ROOT, SIM, sim_daemon

import evaluate

pytestmark = pytest.mark.skipif(os.geteuid() != 0 or not shutil.which("ip"), reason="needs root and iproute2")
URL = "udpm://239.255.76.68:7733?ttl=1"


def sh(*cmd):
    subprocess.run(cmd, check=True)


def test_an_evaluation_served_by_sims_on_two_hosts(tmp_path):
    sh("ip", "link", "add", "rsA", "type", "veth", "peer", "name", "rsB")
    go = tmp_path / "go"
    host_b = subprocess.Popen(["unshare", "--net", "sh", "-c", f"""
        while [ ! -f {go} ]; do sleep 0.05; done
        ip link set lo up && ip addr add 192.168.77.2/24 dev rsB && ip link set rsB up
        ip route add 224.0.0.0/4 dev rsB
        exec {SIM} --lcm-url '{URL}' --sim-id host-b --envs 2"""], stderr=subprocess.DEVNULL)
    expert = None
    try:
        time.sleep(0.2)
        sh("ip", "link", "set", "rsB", "netns", str(host_b.pid))
        sh("ip", "addr", "add", "192.168.77.1/24", "dev", "rsA")
        sh("ip", "link", "set", "rsA", "up")
        subprocess.run(["ip", "route", "replace", "224.0.0.0/4", "dev", "rsA"], check=True)
        go.touch()
        with sim_daemon(URL, "--envs", 2, sim_id="host-a"):
            expert = subprocess.Popen([sys.executable, str(ROOT / "tools" / "expert.py"), "--lcm-url", URL],
                                      stderr=subprocess.DEVNULL)
            args = evaluate.Args(out=str(tmp_path / "ev"), lcm_url=URL, sources="3,9", targets="3,9",
                                 switch_steps="0:20:10", repeats=1, discover_s=3.0)
            assert evaluate.main(args) == 0
        recs = [json.loads(x) for x in (tmp_path / "ev" / "rollouts.jsonl").read_text().splitlines()]
        assert len(recs) == 8
        assert {r["sim_id"] for r in recs} == {"host-a", "host-b"}, "both hosts served rollouts"
    finally:
        if expert:
            expert.kill()
        host_b.kill()
        host_b.wait()
        subprocess.run(["ip", "link", "del", "rsA"], stderr=subprocess.DEVNULL)
        subprocess.run(["ip", "route", "replace", "224.0.0.0/4", "dev", "lo"], stderr=subprocess.DEVNULL)
