"""BOP19 evaluation against the official bop_toolkit outputs on LM-O (real MegaPose results CSV).

Golden: /work/shared/data/megapose_reference_results (README.txt): the toolkit's per-estimate MSSD /
MSPD errors (errors_*.json), per-threshold recalls, ADD(-S) / ADD / ADD-S / Proj2D recalls and the
image-3 VSD errors (summary.json).
"""
import json
import math

import numpy as np
import pytest

from megapose_core.evaluation import BopDataset, EvalConfig, evaluate_bop19, read_bop19_csv
from megapose_core.evaluation.symmetries import symmetry_transformations

REF_DIRNAME = "megapose_reference_results"


@pytest.fixture(scope="module")
def ref_dir(shared_dir):
    d = shared_dir / "data" / REF_DIRNAME
    if not d.is_dir():
        pytest.fail(f"reference results missing: {d}")
    return d


@pytest.fixture(scope="module")
def lmo_csv(ref_dir):
    found = sorted(ref_dir.glob("cnos-fastsammegapose_lmo-test_*.csv"))
    assert found, f"no LM-O MegaPose CSV in {ref_dir}"
    return found[0]


@pytest.fixture(scope="module")
def official(ref_dir):
    d = ref_dir / "official_eval_outputs_lmo"
    out = {"summary": json.loads((d / "summary.json").read_text())}
    for et in ("mssd", "mspd"):
        out[et] = json.loads((d / f"errors_{et}_ntop-1_scene000002.json").read_text())
    return out


@pytest.fixture(scope="module")
def lmo_dataset(lmo_dir):
    return BopDataset(lmo_dir)


@pytest.fixture(scope="module")
def report(lmo_dataset, lmo_csv):
    """Full report without VSD (VSD has its own test, it needs the renderer)."""
    return evaluate_bop19(lmo_dataset, read_bop19_csv(lmo_csv), EvalConfig(), renderer=None)


def _by_key(entries):
    return {(e["im_id"], e["obj_id"], e["est_id"]): e for e in entries}


@pytest.mark.parametrize("error_type", ["mssd", "mspd"])
def test_per_estimate_errors_match_official(report, official, error_type):
    ref = official[error_type]
    mine = report.estimate_errors(error_type)
    assert len(mine) == len(ref) == 1205
    # same estimates, same order as eval_calc_errors writes them
    assert [(e["im_id"], e["obj_id"], e["est_id"]) for e in mine] == [(e["im_id"], e["obj_id"], e["est_id"]) for e in ref]
    mine = _by_key(mine)
    n_inf = 0
    for e in ref:
        m = mine[(e["im_id"], e["obj_id"], e["est_id"])]
        assert m["score"] == e["score"]
        assert sorted(m["errors"]) == sorted(int(g) for g in e["errors"])
        for g, vals in e["errors"].items():
            a, b = vals[0], m["errors"][int(g)][0]
            if math.isinf(a):
                n_inf += 1
                assert math.isinf(b), (e, b)
            else:
                assert b == pytest.approx(a, abs=1e-3), (e, b)
    if error_type == "mssd":
        assert n_inf > 0  # the bounding-sphere early-out is exercised


@pytest.mark.parametrize("error_type", ["mssd", "mspd"])
def test_per_threshold_recalls_and_ar(report, official, error_type):
    ref = official["summary"][error_type]
    m = report.metrics[error_type]
    assert m.n_targets == 1445
    assert list(m.thresholds) == pytest.approx([r["th"] for r in ref["per_threshold"]])
    assert [int(v) for v in m.tp] == [r["tp"] for r in ref["per_threshold"]]
    assert m.recall == pytest.approx([r["recall"] for r in ref["per_threshold"]], abs=1e-12)
    assert m.average_recall == pytest.approx(ref["AR"], abs=1e-4)


def test_bop19_ar_values(report, official):
    exp = official["summary"]["expected_in_bop_toolkit_tests"]
    s = report.summary()
    assert s["ar_mssd"] == pytest.approx(exp["bop19_average_recall_mssd"], abs=1e-4)
    assert s["ar_mspd"] == pytest.approx(exp["bop19_average_recall_mspd"], abs=1e-4)
    assert s["n_targets"] == 1445
    assert s["n_selected"] == 1205


@pytest.mark.parametrize("name,key", [("ad", "add_s_0.1d"), ("add", "add_0.1d"), ("adi", "adi_0.1d"),
                                      ("proj", "proj2d_5px")])
def test_add_family_and_proj_recalls(report, official, name, key):
    ref = official["summary"][name]
    m = report.metrics[name]
    assert m.n_targets == ref["targets"]
    assert int(m.tp[0]) == ref["tp"]
    assert report.summary()[key] == pytest.approx(ref["recall"], abs=1e-4)
    per_obj = report.per_object()
    for obj, r in ref["obj_recalls"].items():
        assert per_obj[int(obj)][key] == pytest.approx(r, abs=1e-4), obj
    assert np.mean([per_obj[int(o)][key] for o in ref["obj_recalls"]]) == pytest.approx(ref["mean_obj_recall"], abs=1e-4)


def test_headline_golden_numbers(report):
    s = report.summary()
    assert s["add_s_0.1d"] == pytest.approx(0.4450, abs=1e-4)
    assert s["add_0.1d"] == pytest.approx(0.3529, abs=1e-4)
    assert s["adi_0.1d"] == pytest.approx(0.6118, abs=1e-4)
    assert s["proj2d_5px"] == pytest.approx(0.4630, abs=1e-4)
    assert 0.0 <= s["rete_5deg_5cm"] <= 1.0


def test_symmetric_objects_get_their_symmetries(lmo_dataset):
    from scipy.spatial import cKDTree
    for obj in lmo_dataset.obj_ids:
        R, t = symmetry_transformations(lmo_dataset.models_info[obj], 0.01)
        expected = 2 if obj in (10, 11) else 1           # 10 eggbox, 11 glue: one discrete symmetry each
        assert R.shape == (expected, 3, 3) and t.shape == (expected, 3)
        assert np.allclose(R[0], np.eye(3)) and np.allclose(t[0], 0)
        if expected == 2:
            # the symmetry maps the model surface onto itself (up to the eval-model sampling / annotation)
            pts = lmo_dataset.model_points(obj)
            d, _ = cKDTree(pts).query(pts @ R[1].T + t[1])
            assert np.median(d) < 0.02 * lmo_dataset.diameter(obj)
            assert not np.allclose(R[1], np.eye(3), atol=0.1)


def test_vsd_image3_against_official(lmo_dataset, lmo_csv, official):
    """VSD errors of image 3 (the only image with depth) vs the toolkit's (vispy renderer).

    The errors are pixel-count ratios (bad pixels / union of the visibility masks, unions of a few
    thousand pixels here); the two renderers rasterise the same meshes, so they may differ on a few
    silhouette / tau-boundary pixels: 3e-3 allows about 5 pixels of a 1500-pixel union. Observed:
    79 of 80 values identical, one differs by 1 pixel (2.7e-4), AR_VSD(im3) identical.
    """
    pytest.importorskip("megapose_core.rendering", reason="VSD needs the project renderer (megapose_core.rendering)")
    from megapose_core.evaluation.vsd import renderer_available
    ok, why = renderer_available()
    if not ok:
        pytest.skip(why)
    rep = evaluate_bop19(lmo_dataset, read_bop19_csv(lmo_csv), error_types=("mssd", "mspd", "vsd"), renderer="auto")
    if "vsd" not in rep.metrics:
        pytest.skip("; ".join(rep.notes))
    ref = official["summary"]["vsd_image3_only"]
    assert rep.metrics["vsd"].n_targets == 8
    assert rep.summary()["n_targets_vsd"] == 8
    mine = _by_key(rep.estimate_errors("vsd"))
    taus = sorted(ref["errors_per_tau"])
    assert len(taus) == 10
    diffs = []
    for i, tau in enumerate(taus):
        for e in ref["errors_per_tau"][tau]:
            m = mine[(e["im_id"], e["obj_id"], e["est_id"])]
            for g, vals in e["errors"].items():
                diffs.append(abs(m["errors"][int(g)][i] - vals[0]))
    assert len(diffs) == 80
    assert max(diffs) <= 3e-3
    assert rep.metrics["vsd"].average_recall == pytest.approx(ref["AR_vsd_im3"], abs=1e-2)
    # AR is reported as mean(AR_MSSD, AR_MSPD) since VSD covers 8 of 1445 targets, and says so
    ar, definition = rep.ar()
    assert "8 of 1445" in definition
    assert ar == pytest.approx((rep.metrics["mssd"].average_recall + rep.metrics["mspd"].average_recall) / 2)


def test_cli_score_json_end_to_end(lmo_dir, lmo_csv, tmp_path, capsys):
    from megapose_core.cli.evaluate import main
    rc = main(["score", "--bop-dir", str(lmo_dir), "--results", str(lmo_csv), "--json", "--out", str(tmp_path),
               "--no-progress"])
    assert rc == 0
    out = capsys.readouterr().out.strip().splitlines()
    summary = json.loads(out[-1])
    for key in ("ar", "ar_vsd", "ar_mssd", "ar_mspd", "add_s_0.1d", "proj2d_5px", "n_targets"):
        assert key in summary
    assert summary["n_targets"] == 1445
    assert summary["ar_mssd"] == pytest.approx(0.49411764705882344, abs=1e-4)
    assert summary["ar_mspd"] == pytest.approx(0.6067128027681661, abs=1e-4)
    assert summary["add_s_0.1d"] == pytest.approx(0.4450, abs=1e-4)
    assert summary["proj2d_5px"] == pytest.approx(0.4630, abs=1e-4)
    if summary["ar_vsd"] is not None:
        assert summary["n_targets_vsd"] == 8
        assert summary["ar_vsd"] == pytest.approx(0.48875, abs=1e-2)
    table = "\n".join(out[:-1])
    assert "ALL" in table and "AR_MSSD" in table
    for obj in (1, 5, 6, 8, 9, 10, 11, 12):
        assert any(line.split()[0] == str(obj) for line in out[:-1] if line.strip())
    assert (tmp_path / "scores.json").is_file()
    pngs = sorted(p.name for p in tmp_path.glob("*.png"))
    assert {"recall_mssd.png", "recall_mspd.png", "recall_add.png", "recall_proj2d.png"} <= set(pngs)
    full = json.loads((tmp_path / "scores.json").read_text())
    assert full["summary"]["n_targets"] == 1445
