"""The paper's numbers in data/paper/ equal the shared copy of the paper, cell by cell, and
experiments/table1.py sets them beside a run's: the difference per cell and the paper's claims."""

import json
import sys

import numpy as np
import pytest
from conftest import ROOT

sys.path.insert(0, str(ROOT / "experiments"))
import compare_worlds  # noqa: E402
import table1  # noqa: E402

KEYS = ("0.25m_2deg", "0.5m_5deg", "5m_10deg")


def test_table1_json_holds_every_cell_of_the_papers_table_1(paper_numbers):
    ours, theirs = table1.read_paper(), paper_numbers["table1"]
    assert ours["sizes_kpts"] == theirs["sizes_kpts"] and ours["full_map_kpts"] == theirs["full_map_kpts"]
    assert tuple(ours["thresholds"]) == KEYS == tuple(theirs["thresholds"])
    assert set(ours["rows"]) == set(theirs["rows"])
    cells = 0
    for row, by_threshold in theirs["rows"].items():
        for k in KEYS:
            assert len(ours["rows"][row][k]) == 4
            for j, value in enumerate(by_threshold[k]):
                assert ours["rows"][row][k][j] == value, (row, k, j)
                cells += 1
    assert cells == 96


def test_graph_sizes_json_holds_the_appendix_table(paper_numbers):
    ours = json.loads((ROOT / "data" / "paper" / "graph_sizes.json").read_text())
    theirs = paper_numbers["graph_sizes"]
    assert ours["columns"] == theirs["columns"] and ours["rows"] == theirs["rows"]
    assert len(ours["rows"]) == 12  # the twelve test slices


def records_from(values, full_kpts=2.8e6, sizes=(30000, 50000, 100000, 200000)):
    """A results.json whose curves pass through ``values[method][threshold]`` at the paper's sizes of
    a full map of ``full_kpts`` (two slices, equal queries, one seed)."""
    recs = []
    for s in ("slice1", "slice2"):
        recs.append(dict(method="full", slice=s, seed=None, budget=0, n_kpts=full_kpts, n_points=1, n_queries=10,
                         n_map_images=1400, recall={k: 1.0 for k in KEYS}))  # fmt: skip
        for method, by_threshold in values.items():
            for j, kpts in enumerate(sizes):
                recall = {k: by_threshold[k][j] for k in KEYS}
                recs.append(dict(method=method, slice=s, seed=0, budget=j, n_kpts=kpts * full_kpts / 2.8e6,
                                 n_points=j, n_queries=10, recall=recall))  # fmt: skip
    return recs


def section(lines, title):
    start = lines.index(title) + 2
    end = next((i for i in range(start, len(lines)) if lines[i].startswith("# ")), len(lines))
    return [x for x in lines[start:end] if x.startswith("| ") and not x.startswith("| method") and "---" not in x]


def test_table1_md_sets_the_paper_beside_the_measured_cell_by_cell_and_claim_by_claim(paper_numbers):
    rows = paper_numbers["table1"]["rows"]
    gat_mean = {k: [v - 0.01 for v in rows["gat-sum"][k]] for k in KEYS}
    lines, at, _ = table1.markdown(records_from({**rows, "gat-mean": gat_mean}))
    assert list(at) == [30000, 50000, 100000, 200000]
    # kpts per map image, here and in the paper (30,000 over its mean of 1,368 test map images)
    assert "Per map image (1,400 map images per test slice) that is 21.4 / 35.7 / 71.4 / 142.9 kpts" in lines[2]
    assert "the paper's 22 / 37 / 73 / 146 over the mean of 1,368 map images" in lines[2]
    diffs = section(lines, "# Measured − the paper, per cell")
    assert len(diffs) == 8 and all(c.strip() == "+0.000" for line in diffs for c in line.split("|")[2:-1])
    verdicts = {
        line.split(" | ")[0][2:]: line.split(" | ")[1:] for line in section(lines, "# The paper's claims, measured")
    }
    # the paper's own numbers: GATConv ties GraphConv at 2 x 10^5 (0.73), so 11 of 12 there
    assert verdicts["GATConv > GraphConv"] == ["11 of 12", "11 of 12", "holds in 11 of 12 |"]
    assert verdicts["ILP(map) > Random"] == ["12 of 12", "12 of 12", "holds |"]
    assert verdicts["every GNN > ILP(map)"] == ["12 of 12", "12 of 12", "holds |"]
    assert verdicts["sum of heads > mean of heads (appendix figure)"] == ["no numbers", "12 of 12", "holds |"]

    # GraphConv measured above GATConv everywhere: that claim does not hold, the others still do
    swapped = {**rows, "graphconv": {k: [v + 0.05 for v in rows["gat-sum"][k]] for k in KEYS}}
    lines, _, _ = table1.markdown(records_from(swapped))
    verdicts = {
        line.split(" | ")[0][2:]: line.split(" | ")[-1] for line in section(lines, "# The paper's claims, measured")
    }
    assert verdicts["GATConv > GraphConv"] == "does not hold |"
    assert verdicts["GATConv > SAGEConv"] == "holds |"
    assert verdicts["sum of heads > mean of heads (appendix figure)"] == "not measured |"
    diffs = section(lines, "# Measured − the paper, per cell")
    graphconv = next(x for x in diffs if x.startswith("| GraphConv |"))
    expected = [rows["gat-sum"][k][j] + 0.05 - rows["graphconv"][k][j] for k in KEYS for j in range(4)]
    assert np.allclose([float(c) for c in graphconv.split("|")[2:-1]], expected, atol=5e-4)


@pytest.mark.parametrize("row", ["gat-sum", "ilp-map", "random"])
def test_the_paper_table_in_table1_md_has_no_missing_cell(row):
    lines, _, _ = table1.markdown(records_from(table1.read_paper()["rows"]))
    title = next(x for x in lines if x.startswith("# Table 1 of the paper"))
    line = next(x for x in section(lines, title) if x.startswith(f"| {table1.ROWS[row]} |"))
    assert "–" not in line and len(line.split("|")[2:-1]) == 12


def test_the_papers_settings_row_is_set_beside_the_papers_gatconv_row(paper_numbers):
    rows = paper_numbers["table1"]["rows"]
    paper_settings = {k: [v - 0.02 for v in rows["gat-sum"][k]] for k in KEYS}
    lines, _, _ = table1.markdown(records_from({**rows, "gat-sum-paper": paper_settings}))
    diffs = section(lines, "# Measured − the paper, per cell")
    row = next(x for x in diffs if x.startswith(f"| {table1.ROWS['gat-sum-paper']} |"))
    assert [c.strip() for c in row.split("|")[2:-1]] == ["-0.020"] * 12
    measured = section(lines, "# Table 1, measured")
    assert sum(x.startswith(f"| {table1.ROWS['gat-sum-paper']} |") for x in measured) == 1


def test_row_by_row_names_the_settings_each_training_used(tmp_path, paper_numbers):
    for name, conf in (("gat-sum-s0", (1, 20, 1.0)), ("gat-sum-s1", (1, 20, 1.0)), ("sage-s0", (128, 10, 0.001))):
        (tmp_path / "train" / name).mkdir(parents=True)
        doc = {"config": {"images_per_step": conf[0], "epochs": conf[1], "loss": {"kc_weight": conf[2]}}}
        (tmp_path / "train" / name / "config.json").write_text(json.dumps(doc))
    settings = table1.training_settings(tmp_path)
    assert settings == {"gat-sum": (1, 20, 1.0), "sage": (128, 10, 0.001)}
    lines, _, _ = table1.markdown(records_from(paper_numbers["table1"]["rows"]), training=settings)
    text = lines[lines.index("# Row by row") + 2]
    assert "GATConv: 1 image per step, 20 epochs, L_KC weighted 1 (the paper's settings)" in text
    assert "SAGEConv: 128 images per step, 10 epochs, L_KC weighted 0.001;" in text
    bare_lines = table1.markdown(records_from(paper_numbers["table1"]["rows"]))[0]
    bare = bare_lines[bare_lines.index("# Row by row") + 2]
    assert "batched" not in bare and "config.json" not in bare and "fast localizer" in bare


def test_selection_rule_rows_are_set_against_the_papers_rule_per_cell(paper_numbers):
    rows = paper_numbers["table1"]["rows"]
    top = {k: [v * 1.1 for v in rows["gat-sum"][k]] for k in KEYS}
    lines, _, _ = table1.markdown(records_from({**rows, "gat-sum+top": top}))
    ratios = section(lines, table1.BEYOND_SECTION)
    row = next(x for x in ratios if x.startswith(f"| {table1.ROWS['gat-sum+top']} |"))
    assert [c.strip() for c in row.split("|")[2:-1]] == ["1.10"] * 12
    assert not any(
        x.startswith(f"| {table1.ROWS['gat-sum+top']} |") for x in section(lines, "# Measured − the paper, per cell")
    )
    assert table1.BEYOND_SECTION not in table1.markdown(records_from(rows))[0]


def _run_folder(path, recall):
    path.mkdir(parents=True)
    cells = {k: {m: dict(mean=v[k], spread=[0] * 4, seeds=3) for m, v in recall.items()} for k in KEYS}
    doc = dict(sizes_kpts=[1, 2, 3, 4], recall=cells)
    (path / "table1.json").write_text(json.dumps(doc))
    return path


def test_compare_worlds_sets_each_beyond_row_against_gatconv_per_world(tmp_path):
    base = {k: [0.1, 0.2, 0.4, 0.8] for k in KEYS}
    better_small = {k: [0.2, 0.3, 0.2, 0.4] for k in KEYS}  # 2.0, 1.5, 0.5, 0.5
    worse = {k: [0.1, 0.1, 0.4, 0.8] for k in KEYS}  # ties and a loss at the smallest sizes
    runs = [_run_folder(tmp_path / "w0", {"gat-sum": base, "gat-sum+best": worse}),
            _run_folder(tmp_path / "w1", {"gat-sum": base, "gat-sum+best": better_small, "gat-sum-time": worse}),
            _run_folder(tmp_path / "w2", {"gat-sum": base, "gat-sum+best": better_small, "gat-sum-time": base}),
            ]  # fmt: skip
    lines = compare_worlds.main(runs, out=tmp_path / "cmp.md")
    assert (tmp_path / "cmp.md").read_text() == "\n".join(lines) + "\n"
    row = next(x for x in lines if x.startswith("| w1 (held out) |"))
    assert [c.strip() for c in row.split("|")[2:-1]] == ["2.00", "1.50", "0.50", "0.50"] * 3
    assert any(x.startswith("| w0 |") for x in lines)  # world 0 shown, not counted as held out
    best = next(x for x in lines if x.startswith(f"- {table1.ROWS['gat-sum+best']}:"))
    assert "12 of 12 cells" in best and "the goal is met" in best
    time = next(x for x in lines if x.startswith(f"- {table1.ROWS['gat-sum-time']}:"))
    assert "0 of 12 cells" in time and "goal" not in time
    assert not any(table1.ROWS["gat-sum+cover"] in x for x in lines)  # a row no run has is left out
    with pytest.raises(compare_worlds.InputError, match="table1.json"):
        compare_worlds.main([tmp_path / "nowhere"])
