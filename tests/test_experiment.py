"""The end-to-end study (experiments/run_experiment.py --quick): results.json, report, reruns."""

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from conftest import ROOT, snapshot

RECALL_KEYS = {"0.25m_2deg", "0.5m_5deg", "5m_10deg"}


def run(out, *args):
    return run_cmd(out, "--quick", *args)


def run_cmd(out, *args):
    cmd = [sys.executable, str(ROOT / "experiments" / "run_experiment.py"), "--out", str(out), *map(str, args)]
    # a hang guard, not a time budget: --quick runs 13 rows, over 15 min when the machine is shared
    return subprocess.run(cmd, capture_output=True, text=True, timeout=2400)


ALL_METHODS = ("random", "ilp-map", "ilp-query", "gat-sum", "gat-mean", "graphconv", "sage", "gat-sum-bce-only",
               "gat-sum-kc-only", "gat-sum+cover", "gat-sum+top", "gat-sum+best", "gat-sum-time")  # fmt: skip
QUICK_BUDGETS = (5, 20, 100, 300)
OUTPUTS = ("results.json", "report.md", "table1.md", "table1.json", "recall_vs_kpts.png", "fig5a_recall_vs_kpts.png",
           "fig5b_classification.png", "fig6_matches.png", "fig7_kept_points.png")  # fmt: skip


def comparable(records):
    """results.json without what may differ between two runs of the same inputs (times, folders)."""
    return sorted((json.dumps({k: v for k, v in r.items() if k not in ("seconds", "eval")}, sort_keys=True)
                   for r in records))  # fmt: skip


def check_outputs(out, slices, methods=ALL_METHODS, budgets=QUICK_BUDGETS, seeds=(0,)):
    for name in OUTPUTS:
        assert (out / name).is_file() and (out / name).stat().st_size > 500, name
    records = json.loads((out / "results.json").read_text())
    keys = {(r["method"], r["slice"], r["seed"], r["budget"]) for r in records if r["method"] != "full"}
    assert keys == {(m, s, seed, b) for m in methods for s in slices for seed in seeds for b in budgets}
    for r in records:
        assert set(r["recall"]) == RECALL_KEYS and r["n_kpts"] > 0
        if r["method"] != "full":
            assert r["n_points"] == r["budget"]
    report = (out / "report.md").read_text()
    for name in OUTPUTS[4:]:
        assert f"({name})" in report, name
    assert "## Table 1, measured" in report and "## Table 1 of the paper" in report and "## Row by row" in report
    table = (out / "table1.md").read_text()
    labels = json.loads((out / "table1.json").read_text())
    assert set(labels["recall"]["0.25m_2deg"]) == set(methods) and len(labels["sizes_kpts"]) == 4
    assert all(f"| {row} |" in table for row in ("Random", "ILP(map)", "GATConv (L_KC only)", "ILP(query)"))
    return records, report


def test_quick_study_every_method_every_output_and_resume_after_a_kill(tmp_path):
    """--quick (tiny, seed 0, every method): killed while the second model trains, rerun: it
    reuses what was finished, completes every output, and gives the records a fresh run gives
    (that one on two Dask workers)."""
    import os
    import signal

    out = tmp_path / "run"
    cmd = [sys.executable, str(ROOT / "experiments" / "run_experiment.py"), "--quick", "--out", str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    seen = []
    for line in proc.stdout:
        seen.append(line)
        if line.startswith("[train gat-sum seed 0] ..."):
            # a second run on the same folder, while the first works: refused at once, nothing written
            second = run(out)
            assert second.returncode != 0 and "another run is using this run folder" in second.stderr, second.stderr
        if line.startswith("[train gat-mean seed 0] ..."):
            break
    time.sleep(4)  # inside gat-mean's training
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert any(line.startswith("[train gat-mean seed 0] ...") for line in seen), "".join(seen)[-3000:]
    assert not (out / "results.json").exists()

    again = run(out)
    assert again.returncode == 0, again.stderr[-3000:]
    debris = [p for p in out.rglob(".*") if ".tmp-" in p.name or ".old-" in p.name]
    assert not debris, debris
    assert "[localize slice0 train queries (cam0) on the full map] reusing" in again.stdout
    assert "[train gat-sum seed 0] reusing" in again.stdout and "[train gat-mean seed 0] ..." in again.stdout
    records, report = check_outputs(out, ["slice0"])
    full = next(r for r in records if r["method"] == "full")
    assert full["recall"]["5m_10deg"] >= 0.8
    rec = {(r["method"], r["budget"]): r for r in records}
    assert rec["ilp-map", 100]["n_localized"] >= rec["random", 100]["n_localized"]  # coverage that random lacks
    assert "## The GNN" in report and (out / "scores" / "slice0" / "gat-sum-kc-only-s0.png").is_file()
    sel = json.loads((out / "selections" / "slice0" / "gat-sum-100-s0.json").read_text())
    assert sel["method"] == "gat-sum" and sel["info"]["kcover_objective"] > 0 and sel["info"]["rule"] == "paper"
    for rule in ("cover", "top", "best"):  # the rule rows select from gat-sum's own scores: no training of their own
        sel = json.loads((out / "selections" / "slice0" / f"gat-sum+{rule}-100-s0.json").read_text())
        assert sel["method"] == f"gat-sum+{rule}" and sel["info"]["rule"] == rule and len(sel["points"]) == 100
        assert sel["info"]["scores"].endswith("gat-sum-s0.npz") and not (out / "train" / f"gat-sum+{rule}-s0").exists()
    assert (
        "# Beyond the paper against GATConv (the paper's rule and inputs), per cell" in (out / "table1.md").read_text()
    )
    time_config = json.loads((out / "train" / "gat-sum-time-s0" / "config.json").read_text())["config"]
    assert (
        time_config["model"]["inputs"] == ["desc", "season"]
        and (out / "scores" / "slice0" / "gat-sum-time-s0.npz").is_file()
    )

    # the same records and Table 1 cells as an uninterrupted run, whose stages ran on a local Dask
    # cluster of two workers (run_experiment.py --jobs 2: jobs.py); it runs a learned and two
    # non-learned rows only, as the whole study again would be the suite's longest run
    # (test_jobs.py compares two whole studies on one scheduler)
    subset = ("random", "ilp-map", "gat-sum")
    fresh = run(tmp_path / "fresh", "--jobs", "2", "--methods", ",".join(subset))
    assert fresh.returncode == 0 and "[jobs] 2 Dask worker(s) at tcp://" in fresh.stderr, fresh.stderr[-3000:]
    fresh_records = json.loads((tmp_path / "fresh" / "results.json").read_text())
    assert {r["method"] for r in fresh_records} == {"full", *subset}
    assert comparable(fresh_records) == comparable([r for r in records if r["method"] in ("full", *subset)])
    cells = [json.loads((folder / "table1.json").read_text()) for folder in (out, tmp_path / "fresh")]
    for key in ("recall", "sizes_kpts"):
        mine, theirs = cells[0][key], cells[1][key]
        if key == "recall":
            mine = {t: {m: v for m, v in row.items() if m in subset} for t, row in mine.items()}
        assert mine == theirs, key

    # a rerun redoes nothing; one more budget runs only that budget's selections
    more = run(out, "--budgets", "5,20,100,300,150")
    assert more.returncode == 0, more.stderr[-3000:]
    ran = [line for line in more.stdout.splitlines() if line.startswith("[select") and line.endswith("...")]
    assert len(ran) == 3 and all("-150-" in line for line in ran), ran  # the random and ILP selections
    assert len(json.loads((out / "results.json").read_text())) == len(records) + len(ALL_METHODS)


def test_cmu_slice_without_data_fails_fast_with_instructions(tmp_path):
    result = run_cmd(tmp_path / "out", "slice4", "slice3", "--data", tmp_path / "data")
    assert result.returncode != 0 and not (tmp_path / "out").exists()
    err = result.stderr
    assert f"{tmp_path / 'data' / 'slice4'}: no such folder" in err and "slice3: no such folder" in err
    assert "kapture_download_dataset.py install Extended-CMU-Seasons_slice3_mapping" in err
    assert "kapture_import_Extended_CMU_Seasons.py -i Extended-CMU-Seasons -o" in err and "--slice-range 3" in err
    assert "extract_kapture.py" in err and "global_features/AP-GeM-LM18" in err
    # a slice whose query kapture lacks its ground-truth poses and global features
    (tmp_path / "data" / "slice4").mkdir(parents=True)
    for part in ("mapping", "query"):
        (tmp_path / "data" / "slice4" / part / "sensors").mkdir(parents=True)
        (tmp_path / "data" / "slice4" / part / "sensors" / "sensors.txt").write_text("# kapture format: 1.1\n")
    result = run_cmd(tmp_path / "out", "slice4", "--data", tmp_path / "data")
    assert result.returncode != 0 and not (tmp_path / "out").exists()
    assert "slice4/query/sensors/trajectories.txt: missing (ground-truth poses)" in result.stderr
    assert "slice4/query/reconstruction/keypoints/r2d2_WASF_N8_big: missing" in result.stderr


def test_cmu_release_imported_by_kaptures_importer_runs_to_a_report(tmp_path, colmap):
    """The real-data path (session split, COLMAP triangulation, retrieval pairs, study) on exactly
    what kapture's kapture_import_Extended_CMU_Seasons.py writes from a synthetic slice in the
    release's text layout (an OPENCV camera with distortion, half of the queries unposed), plus
    the features a user's extractors add."""
    data = tmp_path / "data"
    made = subprocess.run([sys.executable, str(ROOT / "experiments" / "cmu.py"), "synthetic", "--out", str(data)],
                          capture_output=True, text=True, timeout=600)  # fmt: skip
    assert made.returncode == 0, made.stderr[-3000:]
    release = data / "slice4" / "release"
    assert (
        (release / "intrinsics.txt").read_text().splitlines()[1].startswith("c0 OPENCV 640 480 500 500 320 240 -0.12")
    )
    assert (release / "slice4" / "ground-truth-database-images-slice4.txt").is_file()
    assert len(list((release / "slice4" / "camera-poses").glob("*.txt"))) == 11
    names = (data / "slice4" / "query" / "sensors" / "records_camera.txt").read_text()
    assert "img_00000_c1_" in names and "us.jpg" in names
    sensors = (data / "slice4" / "mapping" / "sensors" / "sensors.txt").read_text()
    assert "c1, , camera, OPENCV, 640, 480, 500, 500, 320, 240, -0.12, 0.03" in sensors  # the importer's
    posed = (data / "slice4" / "query" / "sensors" / "trajectories.txt").read_text()
    n_posed = sum(1 for line in posed.splitlines() if line and not line.startswith("#"))
    n_queries = sum(1 for line in names.splitlines() if line and not line.startswith("#"))
    assert 0.3 * n_queries < n_posed < 0.7 * n_queries  # the release publishes about half of the query poses
    before = snapshot(data)
    out = tmp_path / "run"
    result = run_cmd(out, "slice4", "--quick", "--data", data, "--methods", "random,ilp-map,gat-sum")
    assert result.returncode == 0, result.stderr[-3000:]
    assert snapshot(data) == before, "the input kaptures were modified"
    sessions = json.loads((out / "world" / "slice4" / "sessions.json").read_text())["sessions"]
    assert [s["role"] for s in sessions] == ["map"] * 6 + ["query"] * 6
    # the synthetic sessions' dates come through the release's image names: the map's season input
    assert [s["day"] for s in sessions][:3] == ["2010-06-19", "2010-07-03", "2010-08-13"]
    assert json.loads((out / "graphs" / "slice4" / "meta.json").read_text())["season_problem"] is None
    assert (out / "world" / "slice4" / "map" / "reconstruction" / "points3d.txt").is_file()  # COLMAP's
    check_outputs(out, ["slice4"], methods=("random", "ilp-map", "gat-sum"))
    report = (out / "report.md").read_text()
    assert report.startswith("# dglmapsparse: Extended CMU Seasons slice4") and "camera c1 queries" in report
    full = [r for r in json.loads((out / "results.json").read_text()) if r["method"] == "full"]
    assert full[0]["n_queries"] < n_posed  # only posed query sessions are evaluated
    assert full[0]["recall"]["0.25m_2deg"] >= 0.8, full
    # the lens's distortion is honoured end to end: 0.018 m here, 0.11 m when the keypoints are
    # left undistorted under the same camera (measured 2026-12-18)
    queries = json.loads((Path(full[0]["eval"]) / "results.json").read_text())["queries"]
    assert np.median([q["position_error_m"] for q in queries if q["localized"]]) < 0.05


def test_bad_study_options(tmp_path):
    result = run(tmp_path / "x", "--methods", "random,gnn")
    assert result.returncode == 2 and "unknown method(s) ['gnn']" in result.stderr
    for budgets in ("0,100", "-5", ","):
        result = run(tmp_path / "x", "--budgets", budgets)
        assert result.returncode == 2 and "--budgets" in result.stderr and "at least 1" in result.stderr
    result = run(tmp_path / "x", "--seeds", "a")
    assert result.returncode == 2 and "not a comma-separated list of integers" in result.stderr
    assert not (tmp_path / "x").exists()


def test_options_that_would_be_overridden_or_ignored_are_refused(tmp_path, capsys):
    """In-process (argparse's own exit): an option another silently replaced, or one that did
    nothing where it was given, is one line and exit 2."""
    import pytest

    sys.path.insert(0, str(ROOT / "experiments"))
    import run_experiment

    for args, problem in [
        (("--quick", "--preset", "small"), "--quick runs the tiny preset: drop --preset small or --quick"),
        (("--table1", "--methods", "random"), "--table1 is --methods all: give one of them"),
        (("samples", "--jobs", "2"), "samples runs in this process"),
        (("samples", "--scheduler", "tcp://127.0.0.1:9"), "samples runs in this process"),
    ]:
        with pytest.raises(SystemExit) as e:
            run_experiment.main(["--out", str(tmp_path / "x"), *args])
        assert e.value.code == 2 and problem in capsys.readouterr().err, args
    with pytest.raises(SystemExit):
        run_experiment.main(["--help"])
    help_text = " ".join(capsys.readouterr().out.split())
    assert "--ilp-time-limit" in help_text and "(CBC)" not in help_text and "--ilp-max-nodes" in help_text
    assert not (tmp_path / "x").exists()


def test_world_config_is_passed_through_and_a_different_world_is_not_reused(tmp_path):
    config = tmp_path / "dense.json"
    config.write_text(json.dumps({"facade_density": 1.5, "appearance": {"strength": 0.4}}))
    out = tmp_path / "run"
    first = run(out, "--world-config", config, "--methods", "random", "--seeds", "0", "--budgets", "100")
    assert first.returncode == 0, first.stderr[-3000:]
    info = json.loads((out / "world" / "world.json").read_text())
    assert info["config"]["facade_density"] == 1.5 and info["config"]["appearance"]["strength"] == 0.4
    config.write_text(json.dumps({"facade_density": 2.0}))
    again = run(out, "--world-config", config, "--methods", "random", "--seeds", "0", "--budgets", "100")
    assert again.returncode != 0 and "this world differs from the one asked for (config)" in again.stderr
    config.write_text(json.dumps({"facade_densty": 2.0}))
    bad = run(tmp_path / "bad", "--world-config", config)
    assert bad.returncode != 0 and "facade_densty: unknown key" in bad.stderr and not (tmp_path / "bad").exists()


def test_a_study_missing_a_record_is_named():
    """What makes a study without its records fail (exit 1) instead of reporting and exiting 0."""
    sys.path.insert(0, str(ROOT / "experiments"))
    import baselines

    rec = [dict(method="full", slice="slice1", seed=None, budget=1570)]
    rec += [dict(method="random", slice="slice1", seed=s, budget=5) for s in (0, 1)]
    rec += [dict(method="ilp-map", slice="slice1", seed=0, budget=5)]
    assert baselines.missing_records(rec, ["random", "ilp-map"], [5], [0, 1], ["slice1"]) == []
    assert baselines.missing_records(rec, ["random", "gat-sum"], [5, 20], [0, 1], ["slice1", "slice2"])[:3] == [
        ("full", "slice2", None, None), ("random", "slice1", 0, 20), ("random", "slice2", 0, 5)
    ]  # fmt: skip
    assert len(baselines.missing_records([], ["random"], [5], [0], ["slice1"])) == 2  # nothing at all
