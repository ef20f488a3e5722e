"""The rows beyond the paper against GATConv (the paper's rule and inputs) over several worlds.

    python experiments/compare_worlds.py RUN_0 RUN_1 RUN_2 [--held-out RUN_1,RUN_2] [--out FILE.md]

Each RUN is a run folder of ``run_experiment.py`` (its ``table1.json``: every row's mean recall
over its seeds at the paper's four sizes, as fractions of each world's full map). Per row of
``table1.BEYOND`` and per world: its recall over its base row's, per cell; then whether it beats
the base in every cell of the two smallest sizes on every held-out world (issue 23's goal).

May import: dglmapsparse and the study's scripts: table1.
"""

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import table1

from dglmapsparse.io_utils import InputError, atomic_file

SMALLEST = 2  # the goal's sizes: the two smallest of Table 1


def read_run(run):
    path = Path(run) / "table1.json"
    try:
        doc = json.loads(path.read_text())
        return doc["sizes_kpts"], doc["recall"]
    except (OSError, ValueError, KeyError) as e:
        raise InputError(path, f"not a study's table1.json ({type(e).__name__}: {e})") from e


def ratios(recall, row, base):
    """(3 thresholds × 4 sizes) array of ``row``'s mean recall over ``base``'s (NaN where either is missing)."""
    out = np.full((len(table1.KEYS), 4), np.nan)
    for i, k in enumerate(table1.KEYS):
        if row in recall.get(k, {}) and base in recall[k]:
            ours, theirs = (np.array(recall[k][m]["mean"], dtype=float) for m in (row, base))
            with np.errstate(divide="ignore", invalid="ignore"):
                out[i] = np.where(theirs > 0, ours / theirs, np.nan)
    return out


def main(runs, held_out=None, out=None):
    """Markdown lines; ``held_out``: the run folders whose worlds no choice was made on."""
    runs = [Path(r) for r in runs]
    held_out = [Path(r) for r in (held_out if held_out is not None else runs[1:])]
    tables = {r: read_run(r) for r in runs}
    labels = [table1.LABELS[k] for k in table1.KEYS]
    lines = ["Recall over GATConv's (the paper's rule and inputs, the same seeds) per cell; sizes as fractions of"
             " each world's full map (the paper's 3, 5, 10, 20 × 10⁴ of 2.8 × 10⁶ kpts).", ""]  # fmt: skip
    head = [f"{label}, {s}" for label in labels for s in ("3", "5", "10", "20")]
    verdicts = []
    for row, base in table1.BEYOND.items():
        present = [r for r in runs if row in tables[r][1].get(table1.KEYS[0], {})]
        if not present:
            continue
        lines += [f"**{table1.ROWS[row]}**", "", "| world | " + " | ".join(head) + " |", "|---" * (len(head) + 1) + "|"]
        for r in present:
            cells = ratios(tables[r][1], row, base).ravel()
            name = f"{r.name}{' (held out)' if r in held_out else ''}"
            lines.append(f"| {name} | " + " | ".join("–" if np.isnan(c) else f"{c:.2f}" for c in cells) + " |")
        lines.append("")
        small = [ratios(tables[r][1], row, base)[:, :SMALLEST] for r in held_out if r in present]
        if small:
            wins = int(sum((s > 1).sum() for s in small))
            cells = sum(s.size for s in small)
            verdicts.append(f"- {table1.ROWS[row]}: beats GATConv in {wins} of {cells} cells of the two smallest"
                            f" sizes on the {len(small)} held-out world(s)"
                            f"{' — the goal is met' if wins == cells else ''}.")  # fmt: skip
    lines += verdicts
    if out is not None:
        with atomic_file(out) as tmp:
            Path(tmp).write_text("\n".join(lines) + "\n")
    return lines


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", type=Path, help="run folders of experiments/run_experiment.py")
    parser.add_argument(
        "--held-out", help="comma-separated run folders of held-out worlds (default: all but the first)"
    )
    parser.add_argument("--out", type=Path, help="also write the markdown here")
    args = parser.parse_args()
    try:
        held = args.held_out.split(",") if args.held_out else None
        print("\n".join(main(args.runs, held, args.out)))
    except InputError as e:
        sys.exit(f"compare_worlds: error: {e}")
