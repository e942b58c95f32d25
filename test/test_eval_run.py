"""megapose-eval run: the estimator over real LM-O images, results CSV, overlays and the restricted scoring."""
import json

import pytest

from megapose_core.cli.evaluate import main as eval_main
from megapose_core.evaluation.bop_io import read_bop19_csv
from megapose_core.models import random_pose_model, save_run_dir


@pytest.fixture(scope="module")
def run_dirs(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    save_run_dir(random_pose_model("coarse", seed=1, backbone_str="vanilla_resnet18"), root / "coarse")
    save_run_dir(random_pose_model("refiner", seed=2, backbone_str="vanilla_resnet18"), root / "refiner")
    return root


def test_run_on_one_lmo_image(tmp_path, lmo_dir, run_dirs, capsys):
    out = tmp_path / "run"
    rc = eval_main(["run", "--bop-dir", str(lmo_dir), "--scene", "2", "--images", "3", "--out", str(out),
                    "--coarse-run-dir", str(run_dirs / "coarse"), "--refiner-run-dir", str(run_dirs / "refiner"),
                    "--so3-grid-size", "72", "--n-refiner-iterations", "1", "--json"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    targets = [t for t in json.loads((lmo_dir / "test_targets_bop19.json").read_text()) if t["im_id"] == 3]
    assert summary["n_targets"] == sum(t["inst_count"] for t in targets)   # restricted to the image it ran
    assert summary["s_per_image"] > 0 and 0 <= summary["ar"] <= 1
    rows = read_bop19_csv(out / "results.csv", strict=True)
    assert set(rows.im_id.tolist()) == {3} and len(rows) == summary["n_rows"] > 0
    assert (out / "overlays" / "000002_000003.png").is_file() and (out / "scores.json").is_file()


def test_run_reports_bad_input(tmp_path, lmo_dir, capsys):
    assert eval_main(["run", "--bop-dir", str(lmo_dir), "--scene", "2", "--images", "4", "--out", str(tmp_path),
                      "--model", "random"]) == 2
    assert "no RGB file" in capsys.readouterr().err
    assert eval_main(["run", "--bop-dir", str(lmo_dir), "--scene", "2", "--images", "3", "--out", str(tmp_path),
                      "--model", "random", "--detections", str(tmp_path / "none.json")]) == 2


def test_geometric_model_on_lmo_image3_real_depth(tmp_path, lmo_dir, capsys):
    """The issue's command: GT boxes, the training-free model, the image's Kinect depth; BOP19 AR with VSD."""
    out = tmp_path / "geometric"
    rc = eval_main(["run", "--bop-dir", str(lmo_dir), "--scene", "2", "--images", "3", "--detections", "gt",
                    "--model", "geometric", "--depth", "--out", str(out), "--json", "--no-overlays"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    print(summary)
    assert summary["model"] == "geometric" and summary["n_targets_vsd"] == summary["n_targets"] == 8
    assert summary["n_skipped_detections"] == 0
    assert summary["ar"] >= 0.78 and summary["ar_vsd"] >= 0.65 and summary["ar_mssd"] >= 0.8 and summary["ar_mspd"] >= 0.85
    # Without --depth the geometric model refuses to start, with the reason.
    assert eval_main(["run", "--bop-dir", str(lmo_dir), "--scene", "2", "--images", "3", "--out", str(tmp_path),
                      "--model", "geometric"]) == 2
    assert "needs depth" in capsys.readouterr().err
