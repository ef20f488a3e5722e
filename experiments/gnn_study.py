"""The GNN rows of the study: train each method × seed, score the test slices, select, evaluate.

Training uses every slice's graph (camera 0 map images: the training area with its labels; all
map images for L_KC) and validates on the validation slice's held-out queries (slice0, camera 1);
a one-slice world (``--quick``) has no validation slice and validates on its training queries.
Selections follow the paper's rule on the best epoch's scores, with the selection seed equal to the
training seed, and go through the same sparsify → evaluate stages as the baselines. Finished
trainings (``done.json``), scores and evaluations are reused; an interrupted training resumes.

May import: dglmapsparse, baselines, jobs.
"""

import json
import shutil
import time
from pathlib import Path

from baselines import CAMERAS, sparsify_evaluate, stage

from dglmapsparse import config, evaluate, score, select_points, sparsify, train

# gat-sum trained with the paper's own settings (TrainConfig's defaults: one image per step, 20
# epochs, L = L_BCE + L_KC), its own row beside the study's gat-sum; only how it validates (the
# paper does not say at what map size) and how it computes (RUN_FIELDS) are the study's.
PAPER_SETTINGS = {"gat-sum-paper": "gat-sum"}
# Rows beyond the paper: the trained gat-sum's scores (same models, no retraining) selected by
# another rule (select_points.RULES) than the paper's
RULE_ROWS = {f"gat-sum+{rule}": ("gat-sum", rule) for rule in select_points.RULES if rule != "paper"}
METHODS = tuple(train.METHODS) + tuple(PAPER_SETTINGS) + tuple(RULE_ROWS)
# every row beyond the paper: not in its Table 1 (``all``), in ``--quick``
BEYOND_PAPER = ("gat-sum-time", *RULE_ROWS)

# What the study changes from the paper's TrainConfig, and why (docs/gnn.md):
# - 128 images per step and 10 epochs: an epoch of one-image steps takes 35 s on a small world
#   (3,600 steps), 128 per step 4 s; the default experiment trains three seeds and must stay
#   well under 30 minutes;
# - L_KC weighted 0.001, chosen on the validation slice (slice0, camera 1; docs/gnn.md):
#   at weight 1 its gradient (±1 on every point of every image) swamps L_BCE's mean over points,
#   the labels are not learnt (L_BCE stays above the base rate's 0.22) and validation recall at
#   500 points is 0.23-0.30; at 0.01 0.46, at 0.001 0.62 (mean of the three thresholds).
STUDY_CONFIG = {"epochs": 10, "images_per_step": 128, "loss": {"kc_weight": 0.001}}
# Table 1's smallest size as a fraction of the full map (the paper's 3 × 10⁴ of 2.8 × 10⁶ kpts)
SMALLEST_TABLE1_FRACTION = 3e4 / 2.8e6
# Per preset, where it is not STUDY_CONFIG; chosen on the validation slice (docs/gnn.md):
# - dense: the paper's own settings. STUDY_CONFIG fails there (128-image steps with L_KC at 0.001
#   or 1 rank one-session cars first and validate at or below a random selection of the same
#   size); one-image steps with L_KC at 1 validate at 0.765 (epoch 16 of 20, world seed 0),
#   at 0.01 at 0.697 after one epoch (the paper's: 0.676 there). Validation at the smallest
#   Table 1 size in kpts (≈ 22 per map image): 500 points would be 7, and a number of points is
#   not a map size (epochs keep 3-20 kpts per point); g1 from the points' descriptor sums
#   (point_sums: the same equations, quicker steps). Steps of 8 co-visible images (step_images,
#   2.3x less time per image) validate at 0.740 (best of 20 epochs): not better, not taken.
STUDY_CONFIGS = {
    "dense": {"val_kpts_fraction": SMALLEST_TABLE1_FRACTION, "point_sums": True},
}
# how the study validates and computes, not what the model learns: the paper's-settings rows take these too
RUN_FIELDS = ("val_budget", "val_kpts_fraction", "val_threshold", "val_ransac", "point_sums")


def preset_config(preset=None):
    """The study's TrainConfig changes on ``preset`` (STUDY_CONFIG unless STUDY_CONFIGS names it)."""
    return STUDY_CONFIGS.get(preset, STUDY_CONFIG)


def study_config(method, overrides=None, preset=None):
    """``method``'s TrainConfig in the study on ``preset``: the preset's study settings, or for
    the paper's-settings rows the paper's own with the study's ``RUN_FIELDS``; then ``overrides``."""
    method = trained_and_rule(method)[0]  # a rule row trains as its method does
    study = preset_config(preset)
    if method in PAPER_SETTINGS:
        conf = train.method_config(PAPER_SETTINGS[method])
        conf = config.override(conf, {k: v for k, v in study.items() if k in RUN_FIELDS}, "the study's RUN_FIELDS")
    else:
        conf = config.override(train.method_config(method), study, f"the study's settings ({preset or 'default'})")
    return config.override(conf, overrides or {}, "--train-config")


def validation(out, world, slices, val_slice=None, cameras=CAMERAS):
    """The validation slice's held-out camera; without one, the first slice's training camera."""
    name = val_slice or slices[0]
    sensors = [cameras[1]] if val_slice else [cameras[0]]
    s = world / name
    return train.Validation(str(out / "graphs" / name), str(s / "map"), str(s / "query"),
                            str(s / "pairs_query_map.txt"), sensors)  # fmt: skip


def trained_and_rule(method):
    """(the method whose model scores, the selection rule) of a study row."""
    return RULE_ROWS.get(method, (method, "paper"))


def train_method(out, world, slices, method, seed, overrides, timings, val_slice=None, cameras=CAMERAS, preset=None):
    """best.pt of ``method`` trained with ``seed`` (reused when finished, resumed when not)."""
    folder = out / "train" / f"{method}-s{seed}"
    done = folder / "done.json"
    if done.is_file():
        print(f"[train {method} seed {seed}] reusing {folder}")
        return folder / "best.pt"
    print(f"[train {method} seed {seed}] ...", flush=True)
    t = time.perf_counter()
    graphs = [out / "graphs" / name for name in slices]
    conf = study_config(method, overrides, preset)
    _, best = train.main(
        graphs, folder, validation(out, world, slices, val_slice, cameras), conf, seed, resume=True, progress=False
    )
    done.write_text(json.dumps(dict(best=best, seconds=round(time.perf_counter() - t, 1))) + "\n")
    timings[f"train {method} s{seed}"] = round(time.perf_counter() - t, 1)
    return folder / "best.pt"


def score_slice(out, name, trained, seed, checkpoint, timings):
    """The scores of ``name``'s points by ``trained``'s model of ``seed`` (``checkpoint``)."""
    gdir = out / "graphs" / name
    scores_path = out / "scores" / name / f"{trained}-s{seed}.npz"
    stage(f"score {name} {trained} s{seed}", scores_path, lambda: score.main(gdir, checkpoint, scores_path), timings)
    return scores_path


def evaluate_method(out, slice_dir, name, method, seed, checkpoint, budgets, timings, camera=CAMERAS[1], ilp=None):
    """Score ``name`` with ``checkpoint``, select every budget by the row's rule (``ilp``: the
    K-Cover solver of ``cover``), sparsify and evaluate."""
    gdir = out / "graphs" / name
    trained, rule = trained_and_rule(method)
    scores_path = score_slice(out, name, trained, seed, checkpoint, timings)
    for budget in budgets:
        tag = f"{method}-{budget}-s{seed}"
        if (out / "evals" / name / tag).exists():
            continue
        sel = select_points.select("gnn", gdir, budget, ilp, seed=seed, scores=scores_path, rule=rule)
        sel.method = method  # the study's row name; sel.info["rule"] says how it selected
        sel_path = out / "selections" / name / f"{tag}.json"
        sparsify.write_selection(sel_path, sel)
        sparsify_evaluate(out, slice_dir, name, tag, sel_path, timings, camera)


def train_task(out, world, slices, method, seed, overrides, val_slice, cameras, preset, prepared=None):
    """``train_method`` as a task (``jobs``), once every slice is ``prepared``: its stage times."""
    timings = {}
    train_method(out, world, slices, method, seed, overrides, timings, val_slice, cameras, preset)
    return timings


def score_task(out, name, trained, seed, trained_task=None):
    timings = {}
    score_slice(out, name, trained, seed, out / "train" / f"{trained}-s{seed}" / "best.pt", timings)
    return timings


def evaluate_task(out, slice_dir, name, method, seed, budgets, camera, ilp, scored=None):
    timings = {}
    checkpoint = out / "train" / f"{trained_and_rule(method)[0]}-s{seed}" / "best.pt"
    evaluate_method(out, slice_dir, name, method, seed, checkpoint, budgets, timings, camera, ilp)
    return timings


def submit(jobs, out, world, slices, methods, budgets, seeds, overrides=None, val_slice=None, cameras=CAMERAS,
           preset=None, ilp=None, prepared=None):  # fmt: skip
    """Every GNN method × seed as tasks of ``jobs``: one training per trained model (after
    ``prepared``, the slices' preparations), one scoring per model and test slice, then each row's
    selections and evaluations; a rule row shares its trained method's training and scores."""
    test = [name for name in slices if name != val_slice]
    trainings, scorings, tasks = {}, {}, []
    for method in methods:
        trained = trained_and_rule(method)[0]
        for seed in seeds:
            if (trained, seed) not in trainings:
                args = (out, world, slices, trained, seed, overrides, val_slice, cameras, preset, prepared)
                trainings[trained, seed] = jobs.submit(train_task, *args, key=f"train-{trained}-s{seed}")
                tasks.append(trainings[trained, seed])
            for name in test:
                if (trained, seed, name) not in scorings:
                    args = (out, name, trained, seed, trainings[trained, seed])
                    scorings[trained, seed, name] = jobs.submit(
                        score_task, *args, key=f"score-{name}-{trained}-s{seed}"
                    )
                    tasks.append(scorings[trained, seed, name])
                args = (out, world / name, name, method, seed, budgets, cameras[1], ilp, scorings[trained, seed, name])
                tasks.append(jobs.submit(evaluate_task, *args, key=f"evaluate-{name}-{method}-s{seed}"))
    return tasks


def run(out: Path, world: Path, slices, methods, budgets, seeds, overrides=None, timings=None, val_slice=None,
        cameras=CAMERAS, preset=None, ilp=None):  # fmt: skip
    """Every GNN method × seed, one after the other: train once (with ``preset``'s study settings; a
    rule row reuses its trained method's model and scores), then evaluate on each test slice."""
    from jobs import Sequential, merge_timings

    timings = {} if timings is None else timings
    jobs = Sequential()
    tasks = submit(jobs, out, world, slices, methods, budgets, seeds, overrides, val_slice, cameras, preset, ilp)
    merge_timings(timings, jobs.gather(tasks))
    shutil.rmtree(out / "tmp", ignore_errors=True)
    return timings


def training_table(out, methods, seeds):
    """Markdown: per trained model, its best epoch, validation recall and time."""
    lines = [
        "| method | seed | best epoch | val recall (0.25 m / 0.5 m / 5 m) | val #kpts | train s |",
        "|---" * 6 + "|",
    ]
    for method in methods:
        for seed in seeds:
            folder = out / "train" / f"{method}-s{seed}"
            if not (folder / "metrics.json").is_file():
                continue
            m = json.loads((folder / "metrics.json").read_text())
            row = m["epochs"][m["best"]["epoch"]]
            rec = " / ".join(f"{row['val_recall'][k]:.3f}" for k in evaluate.THRESHOLDS)
            secs = sum(e["train_seconds"] + e["val_seconds"] for e in m["epochs"])
            lines.append(f"| {method} | {seed} | {row['epoch'] + 1} | {rec} | {row['val_n_kpts']} | {secs:.0f} |")
    return lines
