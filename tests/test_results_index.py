"""The reported results are traceable: docs/results/index.json checks out (files, sha256 of the
checkpoints' weights, rollout counts, no two disagreeing summaries of one checkpoint and protocol),
docs/results.md's table is the one the index writes, every result number in README.md and
docs/results.md comes from an indexed summary, and oracle-assisted results are labelled."""
import json
import re
from pathlib import Path

import results_index
import steer_scores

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
    for a in index["results"]:      # paired differences (and their SE) between results of one protocol
        for b in index["results"]:
            if a["protocol"] == b["protocol"] and a["steerability"] is not None and b["steerability"] is not None:
                ra, rb = (steer_scores.cell_rates(json.loads((ROOT / e["summary"]).read_text()), str(ROOT / e["summary"]))
                          for e in (a, b))
                d, se, _ = steer_scores.paired(ra, rb, lambda key: key[0] != key[1])
                known |= {f"{abs(d):.3f}", f"{abs(d):.2f}", f"{se:.3f}"}
    for doc in (ROOT / "README.md", ROOT / "docs" / "results.md"):
        text = re.sub(r"`[^`]*`", "", doc.read_text())   # code spans: paths, commands, versions
        stray = sorted({n for n in NUMBER.findall(text) if n not in known})
        assert not stray, f"{doc.name}: numbers not from an indexed result: {stray}"


def test_oracle_results_are_labelled():
    for e in results_index.load()["results"]:
        assert e["oracle"] == bool(steer_scores.oracle_of(str(ROOT / e["checkpoint"]))), e["label"]
    assert "[oracle]" in (ROOT / "docs" / "results.md").read_text()
