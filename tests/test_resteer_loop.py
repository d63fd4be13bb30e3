"""The whole ReSteer loop (tools/resteer_loop.py), smoke preset, end to end through real processes; a rerun skips all.
The SRBC-recipe and seed flags: the srbc.Args they build (no rollouts)."""
import json

import numpy as np
import pytest

import dataset
import resteer_loop
import steer_scores
from cli import UserError

STAGES = ["demos", "base", "eval_base", "cmi_base", "steergen", "ft_steergen", "eval_steergen", "cmi_steergen",
          "srbc", "eval_srbc", "cmi_srbc", "ft_control", "eval_control", "cmi_control",
          "cast_data", "ft_cast", "eval_cast", "cmi_cast"]


def test_srbc_recipe_and_seed_flags_build_the_srbc_args(tmp_path):
    out = tmp_path / "o"
    srbc_of = lambda **kw: resteer_loop.srbc_args(resteer_loop.resolve(  # noqa: E731
        resteer_loop.Args(preset="smoke", out=str(out), **kw)), out, "sim")
    demos, bridges = out / "demos.rsd.zst", out / "steergen" / "steergen.rsd.zst"
    sa, c = srbc_of(), resteer_loop.resolve(resteer_loop.Args(preset="smoke"))
    # seed 0: today's chain (train_bc seed 0, srbc seed 1, SteerGen init, 1:3:15 per frame, prefix keep, 1 round)
    assert (c["seed"], sa.seed, sa.init, sa.collect_checkpoint) == (0, 1, str(out / "ft_steergen" / "policy"),
                                                                    str(out / "ft_steergen" / "policy"))
    assert (sa.train_data, sa.srbc_weight, sa.train_mix) == (f"{demos}:1,{bridges}:3", 15.0, "frame")
    assert (sa.prefix, sa.rounds, sa.out) == ("keep", 1, str(out / "srbc"))
    assert resteer_loop.srbc_round(c, out) == out / "srbc" / "round-00"
    assert srbc_of(seed=3).seed == 4
    sa = srbc_of(srbc_mix="share", srbc_weights="4:2:4")
    assert (sa.train_data, sa.srbc_weight, sa.train_mix) == (f"{demos}:4,{bridges}:2", 4.0, "share")
    sa = srbc_of(srbc_init="base", srbc_prefix="drop")      # collection stays with the SteerGen policy
    assert (sa.init, sa.collect_checkpoint, sa.prefix) == (str(out / "base" / "policy"),
                                                           str(out / "ft_steergen" / "policy"), "drop")
    assert (sa.order, sa.give_up) == ("config", 0)           # smoke's capped collection as published
    q = resteer_loop.srbc_args(resteer_loop.resolve(resteer_loop.Args(preset="quick", out=str(out))), out, "sim")
    # quick (and full): the best oracle-free recipe measured, a capped batch spread over every configuration
    assert (q.order, q.give_up, q.band, q.batch, q.attempts) == ("repeat", 4, "0.1:0.9", 4, 20)
    assert (q.srbc_weight, q.prefix, q.train_data) == (4.0, "drop", f"{demos}:1,{bridges}:3")
    f = resteer_loop.srbc_args(resteer_loop.resolve(resteer_loop.Args(preset="full", out=str(out))), out, "sim")
    assert (f.srbc_weight, f.prefix, f.give_up, f.max_rollouts) == (4.0, "drop", 4, 8000)
    sa = srbc_of(srbc_order="repeat", srbc_give_up=4)
    assert (sa.order, sa.give_up) == ("repeat", 4)
    c = resteer_loop.resolve(resteer_loop.Args(preset="smoke", srbc_rounds=2))
    assert resteer_loop.srbc_round(c, out) == out / "srbc" / "round-01" and srbc_of(srbc_rounds=2).rounds == 2
    resteer_loop.Args(preset="smoke", out=str(out), seed=2, srbc_mix="share", srbc_weights="1:1:2").check()
    for bad in [dict(srbc_weights="1:2"), dict(srbc_weights="1:-3:15"), dict(srbc_weights="0:0:0"),
                dict(srbc_weights="a:b:c"), dict(srbc_mix="x"), dict(srbc_init="x"), dict(srbc_prefix="x"),
                dict(srbc_rounds=0), dict(seed=-2), dict(srbc_order="x"), dict(srbc_give_up=-2)]:
        with pytest.raises(UserError):
            resteer_loop.Args(preset="smoke", out=str(out), **bad).check()
        with pytest.raises(UserError):              # main refuses them before anything runs
            resteer_loop.main(resteer_loop.Args(preset="smoke", out=str(out), **bad))
    assert not out.exists()


def test_lift_steps_serve_evaluations_and_collection_separately_and_are_part_of_the_configuration(tmp_path):
    import srbc
    out = tmp_path / "o"
    q = resteer_loop.resolve(resteer_loop.Args(preset="quick", out=str(out)))
    assert resteer_loop.srbc_args(q, out, "sim").lift_steps == 0            # quick / full: collected without it
    assert "--lift-steps" not in srbc.policy_command(resteer_loop.srbc_args(q, out, "sim"), "ck")
    for label in ("base", "srbc"):                                          # ... and every evaluation served with it
        sa, before = resteer_loop.eval_policy(q, "u", out, label)
        cmd = srbc.policy_command(sa, "ck", before)
        assert cmd[cmd.index("--lift-steps") + 1] == "8"
    assert resteer_loop.resolve(resteer_loop.Args(preset="full"))["lift_steps"] == 8
    c = resteer_loop.resolve(resteer_loop.Args(preset="quick", out=str(out), collect_lift_steps=6, lift_steps=0))
    cmd = srbc.policy_command(resteer_loop.srbc_args(c, out, "sim"), "ck")
    assert cmd[cmd.index("--lift-steps") + 1] == "6" and cmd[cmd.index("--checkpoint") + 1] == "ck"
    sa, before = resteer_loop.eval_policy(c, "u", out, "srbc")
    assert "--lift-steps" not in srbc.policy_command(sa, "ck", before)
    for flag in ("lift_steps", "collect_lift_steps"):
        with pytest.raises(UserError, match="--" + flag.replace("_", "-")):
            resteer_loop.Args(preset="quick", out=str(out), **{flag: 41}).check()
    for policy, lift in (("bus", 8), ("serve", 41)):     # srbc.py itself: serve only, at most 40 steps
        with pytest.raises(UserError, match="--lift-steps"):
            srbc.Args(out=str(out), eval=str(resteer_loop.ROOT / "docs/results/quick/SteerGen_more20k_s0"),
                      init=str(resteer_loop.ROOT / "ckpt/base/policy"), policy=policy, lift_steps=lift).check()
    smoke = resteer_loop.resolve(resteer_loop.Args(preset="smoke", out=str(out), collect_lift_steps=8))
    assert smoke["lift_steps"] == 0 and smoke["base_before_switch"] == 0    # smoke: every policy served alone
    assert resteer_loop.srbc_args(smoke, out, "sim").lift_steps == 0      # the scripted expert collects there
    out.mkdir()
    # a run saved before the options existed ran without the lift: resuming it with the preset's is refused,
    # with what differs; with its values it resumes
    old = resteer_loop.resolve(resteer_loop.Args(preset="quick", lift_steps=0))
    del old["lift_steps"], old["collect_lift_steps"]
    (out / "config.json").write_text(json.dumps(old))
    with pytest.raises(UserError, match="another configuration .*lift_steps 0 there, 8 here"):
        resteer_loop.main(resteer_loop.Args(preset="quick", out=str(out)))
    # one saved when --lift-steps served the collection too: it resumes with the collection lifted as well
    both = resteer_loop.resolve(resteer_loop.Args(preset="quick", lift_steps=8, collect_lift_steps=8))
    del both["collect_lift_steps"]
    (out / "config.json").write_text(json.dumps(both))
    with pytest.raises(UserError, match="collect_lift_steps 8 there, 0 here"):
        resteer_loop.main(resteer_loop.Args(preset="quick", out=str(out)))


def test_base_before_switch_serves_the_base_until_the_switch_in_evaluations_only(tmp_path):
    import srbc
    out = tmp_path / "o"
    q = resteer_loop.resolve(resteer_loop.Args(preset="quick", out=str(out), base_before_switch=0))
    sa, before = resteer_loop.eval_policy(q, "u", out, "srbc")
    assert "--switched-checkpoint" not in srbc.policy_command(sa, "ck", before)
    for preset in ("smoke", "quick", "full"):                   # gated in quick and full, the product's recipe
        assert resteer_loop.resolve(resteer_loop.Args(preset=preset))["base_before_switch"] == (preset != "smoke")
    c = resteer_loop.resolve(resteer_loop.Args(preset="quick", out=str(out)))
    sa, before = resteer_loop.eval_policy(c, "u", out, "srbc")
    cmd = srbc.policy_command(sa, "ck", before)
    assert cmd[cmd.index("--checkpoint") + 1] == str((out / "base" / "policy").resolve())
    assert cmd[cmd.index("--switched-checkpoint") + 1] == "ck" and cmd[cmd.index("--lift-steps") + 1] == "8"
    assert cmd[cmd.index("--lcm-url") + 1] == "u"
    sa, before = resteer_loop.eval_policy(c, "u", out, "base")
    base = srbc.policy_command(sa, "ck", before)
    assert "--switched-checkpoint" not in base and base[base.index("--checkpoint") + 1] == "ck"   # the base alone
    assert "--switched-checkpoint" not in srbc.policy_command(resteer_loop.srbc_args(c, out, "sim"), "ck")  # collection
    with pytest.raises(UserError, match="--base-before-switch"):
        resteer_loop.Args(preset="quick", out=str(out), base_before_switch=2).check()
    old = resteer_loop.resolve(resteer_loop.Args(preset="quick", base_before_switch=0))   # saved before the option
    del old["base_before_switch"]
    out.mkdir()
    (out / "config.json").write_text(json.dumps(old))
    with pytest.raises(UserError, match="another configuration .*base_before_switch 0 there, 1 here"):
        resteer_loop.main(resteer_loop.Args(preset="quick", out=str(out)))


def test_smoke_loop_end_to_end_then_rerun_skips_everything(tmp_path, capsys):
    out = tmp_path / "loop"
    args = resteer_loop.Args(preset="smoke", out=str(out))
    assert resteer_loop.main(args) == 0
    cap = capsys.readouterr()
    md = (out / "results.md").read_text()
    assert cap.out.strip() == md.strip()
    assert all(f"resteer: {s}: running" in cap.err for s in STAGES)
    stages = json.loads((out / "stages.json").read_text())
    assert list(stages) == STAGES and all(v["done"] and v["last_run"] == "ran" for v in stages.values())
    for p in ["demos.rsd.zst", "states.lcmlog", "base/policy/config.json", "steergen/steergen.rsd.zst",
              "ft_steergen/policy/config.json", "srbc/round-00/round.json", "srbc/round-00/ckpt/policy/config.json",
              "cast.rsd.zst", "ft_cast/policy/config.json", "config.json", "cmi_vs_steerability.png", "curves.png"]:
        assert (out / p).exists(), p
    for lb in ("base", "steergen", "srbc", "control", "cast"):
        for p in ("summary.json", "heatmap_grid.png", "score_by_switch_step.png"):
            assert (out / f"eval_{lb}" / p).exists(), (lb, p)
        assert (out / f"cmi_{lb}" / "cmi_summary.json").exists()
    # the four rows, with the evaluations' and CMI scorer's numbers
    for lb, name in [("base", "base"), ("steergen", "+SteerGen"), ("srbc", "+SteerGen+SRBC"),
                     ("control", "equal-steps control (no SRBC set)"), ("cast", "CAST-style")]:
        s = json.loads((out / f"eval_{lb}" / "summary.json").read_text())
        c = json.loads((out / f"cmi_{lb}" / "cmi_summary.json").read_text())["overall"]["cmi_normalized"]
        row = [x for x in md.splitlines() if x.startswith(f"| {name} | ") and " ± " in x]   # the main table
        assert len(row) == 1 and f"{s['steerability_score']:.3f} ± " in row[0] and f"| {c:.3f} |" in row[0]
        # 2 sources x 2 targets x k in {0, 10} x 2 repeats (base, SRBC) or 1 repeat (--side-repeats)
        assert s["num_rollouts"] == (16 if lb in ("base", "srbc") else 8)
    assert "Rollouts per cell: 2 for base and +SteerGen+SRBC, 1 for the other checkpoints" in md
    demos, _ = dataset.load(str(out / "demos.rsd.zst"))     # 2 tasks x 4 + 2 extra stove demos (--extra-demos)
    assert len(demos["episode_id"]) == 10 and (out / "demos_extra0" / "manifest.json").exists()
    # SRBC against the equal-steps control: the paired difference over the cells j != i
    ctl, sr = (steer_scores.cell_rates(json.loads((out / f"eval_{lb}" / "summary.json").read_text()))
               for lb in ("control", "srbc"))
    m, e, n = steer_scores.paired(ctl, sr, lambda k: k[0] != k[1])
    assert n == 4 and f"steerability **{m:+.3f} ± {e:.3f}** (paired over 4 cells j != i)" in md
    assert "H2: Pearson r" in md and "| **total** |" in md and "--preset smoke" in md
    assert ("SRBC recipe: init steergen, demos : bridges : SRBC weights 1:3:15 (per frame), prefix keep, 1 round(s) "
            "of 300 steps; training seed 0 (srbc seed 1).") in md
    # the chain of checkpoints: base -> SteerGen -> SRBC; base -> CAST-style; co-training weights
    info = lambda p: json.loads((out / p / "config.json").read_text())["info"]  # noqa: E731
    assert info("ft_steergen/policy")["init"]["path"] == str(out / "base" / "policy")
    assert info("srbc/round-00/ckpt/policy")["init"]["path"] == str(out / "ft_steergen" / "policy")
    assert [d["weight"] for d in info("srbc/round-00/ckpt/policy")["datasets"]] == [1.0, 3.0, 15.0]
    assert [d["weight"] for d in info("ft_cast/policy")["datasets"]] == [1.0, 3.0]
    # the control: SRBC's fine-tune without the SRBC set (its init, demos : bridges weights, steps, lr, seed)
    ctl_t, srbc_t = info("ft_control/policy")["train"], info("srbc/round-00/ckpt/policy")["train"]
    assert info("ft_control/policy")["init"]["path"] == str(out / "ft_steergen" / "policy")
    assert [d["weight"] for d in info("ft_control/policy")["datasets"]] == [1.0, 3.0]
    assert {k: ctl_t[k] for k in ("steps", "lr", "warmup", "seed", "batch", "mix")} == \
        {k: srbc_t[k] for k in ("steps", "lr", "warmup", "seed", "batch", "mix")} and ctl_t["steps"] == 300
    # CAST-style: every selected bridge cut to its first 5 frames, per-episode arrays consistent
    sg, _ = dataset.load(str(out / "steergen" / "steergen.rsd.zst"))
    ca, meta = dataset.load(str(out / "cast.rsd.zst"))
    assert len(ca["episode_id"]) == len(sg["episode_id"]) >= 2 and meta["cast"]["snippet_frames"] == 5
    assert (ca["episode_frame_count"] == np.minimum(sg["episode_frame_count"], 5)).all()
    assert (ca["episode_frame_start"] == np.r_[0, np.cumsum(ca["episode_frame_count"])[:-1]]).all()
    for e in range(len(ca["episode_id"])):
        s, t, n = sg["episode_frame_start"][e], ca["episode_frame_start"][e], ca["episode_frame_count"][e]
        assert np.array_equal(ca["action"][t:t + n], sg["action"][s:s + n]) and (ca["episode"][t:t + n] == e).all()
        assert np.array_equal(ca["final_eef_pos"][e], sg["eef_pos"][s + n]) 
        d = ca["dist_to_go_m"][t:t + n]                  # path left to the new end: >= 0, shrinking
        assert (d >= 0).all() and (np.diff(d) <= 1e-6).all()
    # a rerun: every stage skipped, nothing changes, the identical report
    before = (out / "stages.json").read_text()
    assert resteer_loop.main(args) == 0
    cap = capsys.readouterr()
    assert "running" not in cap.err and all(f"resteer: {s}: complete, skipped" in cap.err for s in STAGES)
    st2 = json.loads((out / "stages.json").read_text())
    assert all(v["last_run"] == "skipped" for v in st2.values())
    assert {k: v["wall_s"] for k, v in st2.items()} == {k: v["wall_s"] for k, v in json.loads(before).items()}
    assert (out / "results.md").read_text() == md
    # a run made before --steps-control existed (its config.json lacks the key) resumes, not refused
    cfg = json.loads((out / "config.json").read_text())
    (out / "config.json").write_text(json.dumps({k: v for k, v in cfg.items() if k != "steps_control"}))
    assert resteer_loop.main(args) == 0 and json.loads((out / "config.json").read_text()) == cfg
    assert "running" not in capsys.readouterr().err
    with pytest.raises(UserError, match="another configuration"):
        resteer_loop.main(resteer_loop.Args(preset="smoke", out=str(out), base_steps=1000))
    with pytest.raises(UserError, match="extra-demos"):
        resteer_loop.main(resteer_loop.Args(preset="smoke", out=str(tmp_path / "y"), extra_demos="turn_on_stove:2"))
    with pytest.raises(UserError, match="preset"):
        resteer_loop.main(resteer_loop.Args(preset="huge", out=str(tmp_path / "x")))
