"""The reported results are traceable: docs/results/index.json checks out (files, sha256 of the
checkpoints' weights, rollout counts, no two disagreeing summaries of one checkpoint and protocol),
docs/results.md's table is the one the index writes, every result number in README.md and
docs/results.md comes from an indexed summary, oracle-assisted results are labelled, and every
committed summary names its checkpoint and agrees with every other one of the same weights, grid,
seed, layout purpose and noise scale."""
import json
import re
from pathlib import Path

import results_index
import steer_scores
from eval_provenance import lift_of, switched_of

ROOT = Path(__file__).resolve().parent.parent
NUMBER = re.compile(r"(?<![\d.])[01]\.\d{2,3}(?![\d])")


def numbers_of(obj, out: set) -> set:
    """Every float in a summary or entry, as printed with 2 and 3 decimals."""
    if isinstance(obj, dict):
        for v in obj.values():
            numbers_of(v, out)
    elif isinstance(obj, list):
        for v in obj:
            numbers_of(v, out)
    elif isinstance(obj, float):
        out |= {f"{obj:.2f}", f"{obj:.3f}"}
    return out


def test_index_checks_out():
    assert results_index.main(["check"]) == 0
    assert len(results_index.load()["results"]) >= 4


def test_results_page_table_is_the_index():
    doc = (ROOT / "docs" / "results.md").read_text()
    block = doc.split(results_index.BEGIN, 1)[1].split(results_index.END, 1)[0]
    assert block.strip() == results_index.table(results_index.load()).strip()


def test_every_result_number_in_the_readme_and_results_page_is_indexed():
    index = results_index.load()
    known: set = set()
    for e in index["results"]:
        numbers_of(e, known)
        numbers_of(json.loads((ROOT / e["summary"]).read_text()), known)
    rates = {e["summary"]: steer_scores.cell_rates(json.loads((ROOT / e["summary"]).read_text()), str(ROOT / e["summary"]))
             for e in index["results"] if e["steerability"] is not None}   # each read once
    for a in index["results"]:      # paired differences (and their SE) between results of one protocol
        for b in index["results"]:
            if a["protocol"] == b["protocol"] and a["steerability"] is not None and b["steerability"] is not None:
                d, se, _ = steer_scores.paired(rates[a["summary"]], rates[b["summary"]], lambda key: key[0] != key[1])
                known |= {f"{abs(d):.3f}", f"{abs(d):.2f}", f"{se:.3f}"}
    known |= set(NUMBER.findall(results_index.table(index)))   # the over-seeds table: computed from the index
    for doc in (ROOT / "README.md", ROOT / "docs" / "results.md"):
        text = re.sub(r"`[^`]*`", "", doc.read_text())   # code spans: paths, commands, versions
        stray = sorted({n for n in NUMBER.findall(text) if n not in known})
        assert not stray, f"{doc.name}: numbers not from an indexed result: {stray}"


def test_oracle_results_are_labelled():
    for e in results_index.load()["results"]:
        after = e.get("switched_checkpoint")   # served with --switched-checkpoint: either one's oracle counts
        assert e["oracle"] == bool(steer_scores.oracle_of(str(ROOT / e["checkpoint"]))
                                   or (after and steer_scores.oracle_of(str(ROOT / after)))), e["label"]
    assert "[oracle]" in (ROOT / "docs" / "results.md").read_text()


def summary_groups(paths) -> dict:
    """{(weights sha256, protocol and grid, eval seed, layout purpose, noise scale, lift): [(path, scores)]}
    of evaluation summaries; scores = steerability, single-task success, rollouts, per-cell rates."""
    groups: dict = {}
    for p in paths:
        s = json.loads(Path(p).read_text())
        prov, c = s["provenance"], s.get("config", {})
        pol = prov["policy"]
        key = (pol["weights_sha256"], prov["protocol"], tuple(c.get("switch_steps") or ()), c.get("single_task"),
               c.get("sources"), c.get("targets"), c.get("cells"), c.get("step_limit"), prov["seed"],
               c.get("layout_purpose", "eval"), pol.get("noise_scale"), pol.get("n_execute"),
               lift_of(pol.get("checkpoint", ""))[1],    # served with --lift-steps: another policy
               switched_of(pol.get("checkpoint", ""))[1])   # or with --switched-checkpoint
        scores = (results_index.finite(s["steerability_score"]), s["single_task_success"], s["num_rollouts"],
                  steer_scores.cell_rates(s))
        groups.setdefault(key, []).append((str(p), scores))
    return groups


def disagreements(paths) -> list:
    return [[p for p, _ in g] for g in summary_groups(paths).values() if any(sc != g[0][1] for _, sc in g)]


def test_no_two_committed_summaries_of_one_checkpoint_protocol_and_seed_disagree(tmp_path):
    paths = sorted((ROOT / "docs" / "results").rglob("summary.json"))
    assert len(paths) >= 8
    for p in paths:
        assert (json.loads(p.read_text()).get("provenance") or {}).get("policy", {}).get("weights_sha256"), p
    assert disagreements(paths) == []
    s = json.loads(paths[0].read_text())          # the check can fail: a copy with one cell changed
    (tmp_path / "same.json").write_text(json.dumps(s))
    src = next(iter(s["per_task"]))
    tg = next(iter(s["per_task"][src]["success_rate"]))
    k = next(iter(s["per_task"][src]["success_rate"][tg]))
    s["per_task"][src]["success_rate"][tg][k] = 1.0 - s["per_task"][src]["success_rate"][tg][k]
    (tmp_path / "changed.json").write_text(json.dumps(s))
    assert disagreements([paths[0], tmp_path / "same.json"]) == []
    assert disagreements([paths[0], tmp_path / "changed.json"]) == [[str(paths[0]), str(tmp_path / "changed.json")]]
