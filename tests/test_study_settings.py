"""The study's training settings per preset, and the row trained with the paper's own settings."""

import sys
from dataclasses import asdict

import pytest
from conftest import ROOT

sys.path.insert(0, str(ROOT / "experiments"))
import gnn_study  # noqa: E402
import run_experiment  # noqa: E402
import table1  # noqa: E402

from dglmapsparse.train import TrainConfig  # noqa: E402


@pytest.mark.parametrize("preset", ["small", "dense"])
def test_the_papers_settings_row_trains_with_the_papers_settings_and_the_studys_validation_budget(preset):
    conf = asdict(gnn_study.study_config("gat-sum-paper", preset=preset))
    paper = asdict(TrainConfig())
    assert (paper["epochs"], paper["images_per_step"], paper["lr"]) == (20, 1, 1e-3)
    assert (paper["loss"]["k"], paper["loss"]["l1"], paper["loss"]["kc_weight"]) == (30, 0.01, 1.0)
    validation = {k: v for k, v in gnn_study.preset_config(preset).items() if k in gnn_study.RUN_FIELDS}
    assert conf == dict(paper, **validation)
    # the study's own gat-sum row takes the preset's settings: small's own, dense's the paper's
    study = asdict(gnn_study.study_config("gat-sum", preset=preset))
    assert study["images_per_step"] == gnn_study.preset_config(preset).get("images_per_step", 1)
    assert (study == conf) == (preset == "dense")


def test_dense_validates_at_the_smallest_table1_size_small_keeps_its_settings():
    dense = asdict(gnn_study.study_config("gat-sum-paper", preset="dense"))
    assert dense["val_kpts_fraction"] == pytest.approx(table1.read_paper()["sizes_kpts"][0] / 2.8e6)
    assert gnn_study.preset_config("small") is gnn_study.STUDY_CONFIG
    small = asdict(gnn_study.study_config("gat-sum"))
    assert (small["val_budget"], small["val_kpts_fraction"]) == (500, 0.0)


def test_all_is_table1_and_gat_mean_and_the_papers_settings_row_is_named_to_be_added():
    assert run_experiment.method_list("all") == list(run_experiment.ALL)
    assert "gat-sum-paper" not in run_experiment.ALL and "gat-mean" in run_experiment.ALL
    assert run_experiment.method_list("all,gat-sum-paper") == [*run_experiment.ALL, "gat-sum-paper"]
    assert run_experiment.method_list("gat-sum,gat-sum") == ["gat-sum"]
    with pytest.raises(Exception, match="unknown method"):
        run_experiment.method_list("gat-sum-papers")
