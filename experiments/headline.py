"""The README's headline table (Table 1's four rows of the default experiment, beside the paper's
GATConv and ILP(map)) from a study's ``table1.json``, and a study's released copy.

    python experiments/headline.py --run runs/synthetic-small-0                 # print the table
    python experiments/headline.py --run runs/synthetic-small-0 --release data/studies/small-w0

``--release`` copies the run's ``table1.md``, ``table1.json`` and ``results.json`` (each record's
evaluation folder made relative to the run) into DIR, so that the table the README shows stays
checkable after the run folder is gone (``tests/test_docs.py`` compares the two).

May import: dglmapsparse, table1.
"""

import argparse
import json
import shutil
from pathlib import Path

from table1 import KEYS, LABELS, read_paper

from dglmapsparse.io_utils import atomic_dir, to_json

COLUMNS = ("random", "ilp-map", "gat-sum", "ilp-query")  # the default experiment's rows
HEADER = (
    "| threshold | #kpts (≙ the paper's) | Random | ILP(map) | **GATConv** (`gat-sum`) | ILP(query) |"
    " the paper: GATConv / ILP(map) |"
)


def _cell(summary, method, j):
    mean, spread = summary[method]["mean"][j], summary[method]["spread"][j]
    text = f"{mean:.3f}" if spread is None or summary[method]["seeds"] < 2 else f"{mean:.3f} ± {spread:.3f}"
    return f"**{text}**" if method == "gat-sum" else text


def table(doc, paper=None):
    """The headline table's lines from ``table1.json``'s contents ``doc``."""
    paper = paper or read_paper()
    lines = [HEADER, "|---" * 7 + "|"]
    for k in KEYS:
        summary = doc["recall"][k]
        for j, kpts in enumerate(doc["sizes_kpts"]):
            size = f"{int(kpts):,} (≙ {paper['sizes_kpts'][j] // 10**4} × 10⁴)"
            theirs = f"{paper['rows']['gat-sum'][k][j]:.2f} / {paper['rows']['ilp-map'][k][j]:.2f}"
            cells = [LABELS[k], size, *(_cell(summary, m, j) for m in COLUMNS), theirs]
            lines.append("| " + " | ".join(cells) + " |")
    return lines


def release(run, out):
    """A copy of the run's Table 1 and records into ``out`` (atomically), folders made relative."""
    run = Path(run)
    records = json.loads((run / "results.json").read_text())
    for r in records:
        if r.get("eval"):
            r["eval"] = str(Path(r["eval"]).relative_to(run.absolute())) if Path(r["eval"]).is_absolute() else r["eval"]
    with atomic_dir(out) as tmp:
        for name in ("table1.md", "table1.json"):
            shutil.copy(run / name, tmp / name)
        (tmp / "results.json").write_text(to_json(records, indent=1) + "\n")


def main(run, out=None):
    if out:
        release(run, out)
    lines = table(json.loads((Path(out or run) / "table1.json").read_text()))
    print("\n".join(lines))
    return lines


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run", required=True, type=Path, help="a run folder of experiments/run_experiment.py")
    parser.add_argument("--release", type=Path, help="copy its Table 1 and records into this folder")
    args = parser.parse_args()
    main(args.run, args.release)
