"""The paper's Table 1 from a run's results.json, beside the paper's own numbers.

    python experiments/table1.py --run runs/synthetic-small-0        # writes RUN/table1.md

Rows as in the paper (Random, ILP(map), GraphConv, SAGEConv, GATConv, its two loss ablations,
ILP(query)) plus GATConv with the mean of heads (the appendix); columns the three thresholds ×
four map sizes. The sizes are the fractions of the full map's #kpts that 3, 5, 10 and 20 × 10⁴
are of the paper's 2.8 × 10⁶ (the full map: the mean over the run's test slices). Each cell: every
(method, slice, seed) curve recall(#kpts) interpolated linearly, averaged over the test slices
weighted by their queries (the paper's caption), then the mean ± standard deviation over seeds
(deterministic methods run once: no spread). The paper's numbers come from ``data/paper/table1.json``.

May import: dglmapsparse.
"""

import argparse
import json
from pathlib import Path

import numpy as np

from dglmapsparse import evaluate
from dglmapsparse.io_utils import to_json

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "data" / "paper" / "table1.json"
ROWS = {  # results.json method name: the paper's row label
    "random": "Random",
    "ilp-map": "ILP(map)",
    "graphconv": "GraphConv",
    "sage": "SAGEConv",
    "gat-sum": "GATConv",
    "gat-sum-paper": "GATConv, the paper's training settings",
    "gat-sum-bce-only": "GATConv (L_BCE only)",
    "gat-sum-kc-only": "GATConv (L_KC only)",
    "gat-mean": "GATConv, mean of heads (appendix)",
    "ilp-query": "ILP(query)",
    "gat-sum+cover": "GATConv + cover (beyond the paper)",
    "gat-sum+top": "GATConv + top (beyond the paper)",
    "gat-sum+best": "GATConv + best (beyond the paper)",
    "gat-sum-time": "GATConv + season input (beyond the paper)",
}
# Rows beyond the paper: the row each is measured against, per cell. The selection-rule rows select
# from that row's trained models; gat-sum-time trains its own, with the map images' dates as well.
BEYOND = {"gat-sum+cover": "gat-sum", "gat-sum+top": "gat-sum", "gat-sum+best": "gat-sum", "gat-sum-time": "gat-sum"}
BEYOND_SECTION = "# Beyond the paper against GATConv (the paper's rule and inputs), per cell"
# Rows measured against another row of the paper's table: gat-sum trained with the paper's own
# settings is the paper's GATConv row as much as the study's gat-sum is.
PAPER_ROW = {"gat-sum-paper": "gat-sum"}
KEYS = tuple(evaluate.THRESHOLDS)
PAPER_GRAPH_SIZES = PAPER.parent / "graph_sizes.json"  # the appendix's table
LABELS = {"0.25m_2deg": "0.25 m, 2°", "0.5m_5deg": "0.5 m, 5°", "5m_10deg": "5 m, 10°"}


def read_paper(path=PAPER):
    return json.loads(Path(path).read_text())


def paper_fractions(paper=None):
    """Table 1's four sizes as shares of the paper's full map (1.07 % to 7.1 %)."""
    paper = paper or read_paper()
    return np.asarray(paper["sizes_kpts"], float) / paper["full_map_kpts"]


def sizes(records, paper=None):
    """The four Table 1 map sizes (#kpts) of this run: the paper's fractions of its full map."""
    full = [r["n_kpts"] for r in records if r["method"] == "full"]
    if not full:
        return np.array([])
    return np.round(np.mean(full) * paper_fractions(paper))


def per_seed(records, at, key):
    """{method: (seeds × sizes) array}: the Table 1 value of each seed's run (NaN out of range)."""
    sparse = [r for r in records if r["method"] != "full" and r["recall"]]
    out = {}
    for seed in sorted({r["seed"] for r in sparse}):
        for method, vals in evaluate.interpolate_recall([r for r in sparse if r["seed"] == seed], at, key).items():
            out.setdefault(method, []).append(vals)
    return {m: np.array(v) for m, v in out.items()}


def measured(records, at):
    """{key: {method: (mean, spread, n_seeds)}} with mean and spread arrays over ``at``."""
    out = {}
    for key in KEYS:
        out[key] = {}
        for method, runs in per_seed(records, at, key).items():
            spread = runs.std(axis=0, ddof=1) if len(runs) > 1 else np.full(len(at), np.nan)
            out[key][method] = (runs.mean(axis=0), spread, len(runs))
    return out


def limited(records, at):
    """{method: bool per size}: whether an ILP solve behind the cell stopped at its node limit (any
    record of the method's curves that the size is interpolated between, ``ilp_status``)."""
    marks = {}
    for r in records:
        if r["method"] != "full" and r.get("recall"):
            marks.setdefault(r["method"], np.zeros(len(at), bool))
    curves = {}
    for r in records:
        if r["method"] in marks:
            curves.setdefault((r["method"], r.get("slice"), r.get("seed")), []).append(r)
    for (method, _, _), rs in curves.items():
        rs = sorted(rs, key=lambda r: r["n_kpts"])
        x = np.array([r["n_kpts"] for r in rs], dtype=np.float64)
        hit = np.array([r.get("ilp_status") == "node limit" for r in rs])
        lo = np.clip(np.searchsorted(x, at, "right") - 1, 0, len(x) - 1)
        hi = np.clip(np.searchsorted(x, at, "left"), 0, len(x) - 1)
        marks[method] |= hit[lo] | hit[hi]
    return marks


def labels_line(run):
    """The training labels' K-Cover solves (graphs/*/labels_train.json): status and gap per slice."""
    docs = {p.parent.name: json.loads(p.read_text()) for p in sorted(Path(run).glob("graphs/*/labels_train.json"))}
    if not docs:
        return []
    parts = [f"{name} {d['status']} (gap {d['gap']:.2%})" for name, d in docs.items()]
    return [f"The GNNs' training labels (K-Cover on the training queries): {', '.join(parts)}.", ""]


def _cell(mean, spread):
    if np.isnan(mean):
        return "–"
    return f"{mean:.3f}" if np.isnan(spread) else f"{mean:.3f} ± {spread:.3f}"


def _header(at, unit):
    cols = [f"{LABELS[k]}<br>{unit(x)}" for k in KEYS for x in at]
    return ["| method | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]


def markdown(records, methods=None, paper=None, setting="synthetic", training=None):
    """table1.md's lines: the measured table, the paper's, and where their orderings agree."""
    paper = paper or read_paper()
    at = sizes(records, paper)
    got = measured(records, at)
    present = [m for m in ROWS if m in got[KEYS[0]] and (methods is None or m in methods)]
    n_seeds = {m: got[KEYS[0]][m][2] for m in present}
    full = np.mean([r["n_kpts"] for r in records if r["method"] == "full"])
    images = [r.get("n_map_images") for r in records if r["method"] == "full"]
    per_image = ""
    if images and all(images):  # results of runs before 2026-12-18 do not carry it
        n = np.mean(images)
        graph_sizes = json.loads(PAPER_GRAPH_SIZES.read_text())
        v_m = graph_sizes["columns"].index("V_m")
        paper_images = float(np.mean([row[v_m] for row in graph_sizes["rows"]]))
        per_image = (
            f" Per map image ({n:,.0f} map images per test slice) that is "
            + " / ".join(f"{a / n:.1f}" for a in at)
            + f" kpts; the paper's {' / '.join(f'{p / paper_images:.0f}' for p in paper['sizes_kpts'])}"
            f" over the mean of {paper_images:,.0f} map images of its test slices (its appendix)."
        )
    lines = [
        "# Table 1, measured",
        "",
        "Localization recall of the test queries at equal map size (#kpts of the sparsified map), each"
        " curve interpolated, averaged over the test slices weighted by their queries, mean ± standard"
        " deviation over seeds (" + ", ".join(f"{m} {n}" for m, n in n_seeds.items()) + " seeds). The sizes"
        f" are the paper's fractions of the full map ({full:,.0f}"
        " kpts here, 2.8 × 10⁶ in the paper): "
        + ", ".join(f"{int(a):,} (≙ {p / 1e4:g} × 10⁴)" for a, p in zip(at, paper["sizes_kpts"]))
        + "."
        + per_image
        + " – : a curve does not reach that size.",
        "",
        *_header(at, lambda x: f"{int(x):,}"),
    ]
    marks = limited(records, at)
    for m in present:
        cells = [
            _cell(got[k][m][0][j], got[k][m][1][j]) + (" *" if marks[m][j] else "")
            for k in KEYS
            for j in range(len(at))
        ]
        lines.append(f"| {ROWS[m]} | " + " | ".join(cells) + " |")
    if any(marks[m].any() for m in present):
        lines += ["", "\\* an ILP solve behind the cell stopped at its branch-and-bound node limit with its best"
                  " selection (the same on any machine; `ilp_status` and `ilp_gap` in results.json)."]  # fmt: skip
    lines += ["", f"# Table 1 of the paper ({paper['source']})", ""]
    lines += [f"> {paper['caption']}" if paper.get("caption") else "(caption not copied)", ""]
    lines += _header(paper["sizes_kpts"], lambda x: f"{x / 1e4:g} × 10⁴")
    note = paper.get("provenance")
    for m, row in paper["rows"].items():
        lines.append(
            f"| {ROWS.get(m, m)} | " + " | ".join(_paper_cell(row[k][j]) for k in KEYS for j in range(4)) + " |"
        )
    if note:
        lines += ["", f"Provenance: {note}"]
    lines += ["", "# Measured − the paper, per cell", ""]
    lines += differences(got, paper, present) + [""]
    lines += ["", "# The paper's claims, measured", ""]
    lines += claims(got, paper, present) + [""]
    beyond = [m for m in present if m in BEYOND and BEYOND[m] in present]
    if beyond:
        lines += ["", BEYOND_SECTION, ""]
        lines += beyond_ratios(got, beyond, at) + [""]
    lines += ["", "# Orderings, measured against the paper", ""]
    lines += comparison(got, paper, present) + [""]
    lines += paragraphs(got, paper, present, at, setting, training)
    return lines, at, got


def _paper_cell(v):
    return "–" if v is None else f"{v:.3f}"


def differences(got, paper, present):
    """The measured mean minus the paper's number, per cell of the rows both tables hold. The sizes
    are the same fractions of each full map, not the same #kpts."""
    lines = _header(paper["sizes_kpts"], lambda x: f"{x / 1e4:g} × 10⁴")
    for m in present:
        row = paper["rows"].get(PAPER_ROW.get(m, m))
        if row is None:
            continue
        cells = []
        for k in KEYS:
            for j in range(4):
                mean, theirs = got[k][m][0][j], row[k][j]
                cells.append("–" if theirs is None or np.isnan(mean) else f"{round(mean - theirs, 3) + 0.0:+.3f}")
        lines.append(f"| {ROWS[m]} | " + " | ".join(cells) + " |")
    return lines


def beyond_ratios(got, rows, at):
    """Each row beyond the paper: its mean recall over its ``BEYOND`` row's (same seeds), per cell."""
    lines = [
        "Recall of the row over GATConv's (the paper's rule, random above 0.1, on descriptors alone; the same"
        " training seeds, and for a selection rule the same trained models); > 1: the row keeps the better map.",
        "",
        *_header(at, lambda x: f"{int(x):,}"),
    ]
    for m in rows:
        cells = []
        for k in KEYS:
            for j in range(len(at)):
                ours, base = got[k][m][0][j], got[k][BEYOND[m]][0][j]
                cells.append("–" if np.isnan(ours) or np.isnan(base) or base <= 0 else f"{ours / base:.2f}")
        lines.append(f"| {ROWS[m]} | " + " | ".join(cells) + " |")
    return lines


# (claim, [(better, worse), ...]): the orderings the paper's text and tables state
CLAIMS = (
    ("GATConv > GraphConv", [("gat-sum", "graphconv")]),
    ("GATConv > SAGEConv", [("gat-sum", "sage")]),
    ("full loss > L_BCE only", [("gat-sum", "gat-sum-bce-only")]),
    ("L_BCE only > L_KC only", [("gat-sum-bce-only", "gat-sum-kc-only")]),
    ("every GNN > ILP(map)", [(m, "ilp-map") for m in ("graphconv", "sage", "gat-sum", "gat-mean")]),
    ("ILP(map) > Random", [("ilp-map", "random")]),
    ("ILP(query) > ILP(map)", [("ilp-query", "ilp-map")]),
    ("sum of heads > mean of heads (appendix figure)", [("gat-sum", "gat-mean")]),
)


def _holds(values, pairs):
    """(cells where every pair is ordered so, cells where every pair has both values): a pair with a
    row the table lacks (None) is left out; a cell a curve does not reach (NaN) is not counted."""
    held = known = 0
    for k in KEYS:
        for j in range(4):
            pair_values = [(values(a, k, j), values(b, k, j)) for a, b in pairs]
            pair_values = [(x, y) for x, y in pair_values if x is not None and y is not None]
            if not pair_values or any(np.isnan(x) or np.isnan(y) for x, y in pair_values):
                continue
            known += 1
            held += all(x > y for x, y in pair_values)
    return held, known


def _verdict(held, known):
    if not known:
        return "not measured"
    return "holds" if held == known else ("does not hold" if held == 0 else f"holds in {held} of {known}")


def claims(got, paper, present):
    """Per claim of the paper: in how many of Table 1's cells it holds in the paper's numbers and in
    the measured means (every pair of a claim ordered so), and the verdict here."""

    def ours(m, k, j):
        return got[k][m][0][j] if m in present else None

    def theirs(m, k, j):
        return paper["rows"].get(m, {}).get(k, [None] * 4)[j]

    lines = [
        "A claim holds in a cell when each of its orderings holds there, among the rows the table holds"
        " (measured: the means over seeds; the paper gives the mean of heads only as a figure).",
        "",
        "| claim | the paper's cells | measured cells | verdict here |",
        "|---|---|---|---|",
    ]
    for claim, pairs in CLAIMS:
        p_held, p_known = _holds(theirs, pairs)
        m_held, m_known = _holds(ours, pairs)
        paper_text = f"{p_held} of {p_known}" if p_known else "no numbers"
        lines.append(f"| {claim} | {paper_text} | {m_held} of {m_known} | {_verdict(m_held, m_known)} |")
    return lines


def comparison(got, paper, present):
    """Per row, facts: its rank among the rows both tables hold, and its ratio to ILP(map)."""
    both = [m for m in present if m in paper["rows"]]
    lines = [
        "Rank of each row among the " + f"{len(both)} rows both tables hold (1 = best), per threshold at the"
        " smallest size; the ratio to ILP(map) at the smallest size:",
        "",
        "| method | " + " | ".join(f"rank {LABELS[k]} measured / paper" for k in KEYS) + " | ratio to ILP(map) at "
        f"{LABELS[KEYS[0]]} measured / paper |",
        "|---" * (len(KEYS) + 2) + "|",
    ]
    ranks = {}
    for k in KEYS:
        ours = _ranks({m: got[k][m][0][0] for m in both})
        theirs = _ranks({m: paper["rows"][m][k][0] for m in both})
        ranks[k] = (ours, theirs)
    for m in both:
        cells = [f"{ranks[k][0].get(m, '–')} / {ranks[k][1].get(m, '–')}" for k in KEYS]
        k = KEYS[0]
        ours = got[k][m][0][0] / got[k]["ilp-map"][0][0] if "ilp-map" in got[k] and got[k]["ilp-map"][0][0] else np.nan
        theirs = _ratio(paper["rows"][m][k][0], paper["rows"].get("ilp-map", {}).get(k, [None])[0])
        lines.append(f"| {ROWS[m]} | " + " | ".join(cells) + f" | {ours:.2f} / {theirs} |")
    agree = sum(ranks[k][1].get(m) is not None and ranks[k][0].get(m) == ranks[k][1][m] for k in KEYS for m in both)
    known = sum(ranks[k][1].get(m) is not None for k in KEYS for m in both)
    lines += [
        "",
        f"Same rank in {agree} of the {known} (row, threshold) cells at the smallest size that the paper's"
        " file fills (data/paper/table1.json).",
    ]
    return lines


# Where the benchmark differs from the paper's, whatever the numbers (docs/synthetic-world.md).
LOCALIZER = "recall comes from this package's fast localizer (pycolmap's RANSAC)."
PAPER_TRAINING = (1, 20, 1.0)  # one map image per step, 20 epochs, L_KC weighted 1 (the paper's Sec. 4)
SETTING = {
    "synthetic": (
        "The measured rows come from this run's synthetic world, not from CMU: its slices are a fraction of a CMU"
        " slice's size (the sizes above are scaled to it), its descriptors are synthetic (a class-dependent"
        " appearance plus noise, not R2D2 on real images), its seasonal change follows per-class rules (facades and"
        " poles stay, foliage changes texture every season and is mostly gone in winter, parked cars last one"
        " session, ground is ambiguous), its map points are the mapping points detected at least twice (not a COLMAP"
        " triangulation), retrieval uses synthetic global features; {training} Agreement in ordering is the"
        " test that carries over; the absolute recalls do not."
    ),
    "cmu": (
        "The measured rows come from Extended CMU Seasons slices, as the paper's, with this package's pipeline: the"
        " local and global features the data folder holds, sessions taken as UTC capture days, the map triangulated by"
        " COLMAP from retrieval pairs, only the slices of this run; {training}"
    ),
}


def training_settings(run):
    """``{method: (images per step, epochs, L_KC weight)}`` of the run's trainings (their config.json)."""
    found = {}
    for path in sorted(Path(run).glob("train/*-s*/config.json")):
        conf = json.loads(path.read_text())["config"]
        method = path.parent.name.rsplit("-s", 1)[0]
        found[method] = (conf["images_per_step"], conf["epochs"], conf["loss"]["kc_weight"])
    return found


def training_sentence(settings):
    """What the GNN rows were trained with, by setting, against the paper's; then the localizer."""
    if not settings:
        return LOCALIZER[0].upper() + LOCALIZER[1:]
    groups = {}
    for method, s in settings.items():
        groups.setdefault(s, []).append(ROWS.get(method, method))
    parts = [
        f"{', '.join(rows)}: {b} image{'s' * (b > 1)} per step, {e} epochs, L_KC weighted {w:g}"
        + (" (the paper's settings)" if (b, e, w) == PAPER_TRAINING else "")
        for (b, e, w), rows in sorted(groups.items())
    ]
    return (
        "the GNN rows are trained as each training's config.json says (" + "; ".join(parts) + "; the paper: one"
        " image per step, 20 epochs, L_KC weighted 1), and " + LOCALIZER
    )


def paragraphs(got, paper, present, at, setting="synthetic", training=None):
    """One paragraph of facts per row: its measured range, rank, ordering against ILP(map), the paper
    (``training``: ``training_settings`` of the run)."""
    lines = ["# Row by row", "", SETTING[setting].format(training=training_sentence(training or {})), ""]
    k0 = KEYS[0]
    for m in present:
        mean = {k: got[k][m][0] for k in KEYS}
        vals = [v for k in KEYS for v in mean[k] if not np.isnan(v)]
        text = (
            f"**{ROWS[m]}**: measured {min(vals):.3f}–{max(vals):.3f} over the cells it reaches"
            if vals
            else (f"**{ROWS[m]}**: reaches none of the sizes")
        )
        if "ilp-map" in got[k0] and m not in ("ilp-map",):
            ref = np.array([got[k]["ilp-map"][0] for k in KEYS])
            ours = np.array([mean[k] for k in KEYS])
            both = ~np.isnan(ref) & ~np.isnan(ours)
            if both.any():
                text += f"; above ILP(map) in {int((ours > ref)[both].sum())} of the {int(both.sum())} cells both reach"
        spread = [got[k][m][1] for k in KEYS]
        if got[k0][m][2] > 1:
            text += f"; the largest spread over seeds {np.nanmax(spread):.3f}"
        row = paper["rows"].get(PAPER_ROW.get(m, m))
        known = [(k, 0, row[k][0]) for k in KEYS if row and row[k][0] is not None]  # the smallest size
        if known:
            text += ". The paper: " + ", ".join(
                f"{v:.2f} at {paper['sizes_kpts'][j] / 1e4:g} × 10⁴ ({LABELS[k]}; measured here "
                f"{_cell(mean[k][j], np.nan)} at {int(at[j]):,})"
                for k, j, v in known
            )
        else:
            text += ". The paper's numbers for this row are not in data/paper/table1.json"
        lines += [text + ".", ""]
    return lines


def _ratio(a, b):
    return "–" if a is None or not b else f"{a / b:.2f}"


def _ranks(values):
    """{method: rank} by descending value, NaN/None last and unranked."""
    valid = {m: v for m, v in values.items() if v is not None and not np.isnan(v)}
    order = sorted(valid, key=lambda m: -valid[m])
    return {m: i + 1 for i, m in enumerate(order)}


def main(run, methods=None, setting=None):
    run = Path(run)
    records = json.loads((run / "results.json").read_text())
    setting = setting or ("synthetic" if (run / "world" / "world.json").is_file() else "cmu")
    lines, at, got = markdown(records, methods, setting=setting, training=training_settings(run))
    first = lines.index("") if "" in lines else len(lines)
    lines = lines[: first + 1] + labels_line(run) + lines[first + 1 :]
    (run / "table1.md").write_text("\n".join(lines) + "\n")
    summary = {k: {m: dict(mean=v[0].tolist(), spread=v[1].tolist(), seeds=v[2]) for m, v in d.items()}
               for k, d in got.items()}  # fmt: skip
    (run / "table1.json").write_text(to_json(dict(sizes_kpts=at.tolist(), recall=summary), indent=1) + "\n")
    return lines


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run", required=True, type=Path, help="a run folder of experiments/run_experiment.py")
    print("\n".join(main(parser.parse_args().run)))
