"""The fast training recipe: a smaller crop size recorded in the run (``render_size``), object regions cut
once per image and cached, autocast chosen for the CPU, and the training benchmark.

Data: a tiny BOP dataset of procedural objects rendered here (never the evaluation objects).
"""
import dataclasses

import numpy as np
import pytest
import torch
import yaml

from megapose_core.examples import bundled_example
from megapose_core.geometry.crops import crop_geometry, crop_rgbd
from megapose_core.estimators import create_estimator
from megapose_core.inference import parse_random_model
from megapose_core.inference.network_inputs import REFINER_RGB_LAYOUT, build_network_inputs
from megapose_core.runtime import cpu_has_fast_bf16
from megapose_core.inference.stages import layout_of, shares_view0_input
from megapose_core.meshes import MeshDatabase
from megapose_core.models import ConfigError, config_from_dict, create_pose_model, load_pose_model
from megapose_core.models.checkpoint import save_run_dir
from megapose_core.models.embedded import EMBEDDED_BACKBONE, EMBEDDED_RENDER_SIZE
from megapose_core.training.augmentation import AugmentationConfig
from megapose_core.training.bop_samples import (BopTrainingData, cut_region, object_region_box,
                                                procedural_meshes, write_demo_bop_dataset)
from megapose_core.training.distributed import LoopOptions, Precision, process_renderer
from megapose_core.training.perturbation import perturb_poses
from megapose_core.training.refiner_training import RefinerRecipe, object_region_of, refiner_config_dict


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    meshes = procedural_meshes(3, seed=4)
    renderer = process_renderer(MeshDatabase(meshes))
    root = write_demo_bop_dataset(tmp_path_factory.mktemp("bop") / "synt", renderer, meshes, n_scenes=2,
                                  images_per_scene=2, objects_per_image=2, hw=(480, 640), seed=5)
    data = BopTrainingData([root], augmentation=None)
    mesh_db = data.mesh_database()
    renderer.add_meshes(mesh_db)
    return {"root": root, "data": data, "mesh_db": mesh_db, "renderer": renderer}


def _opts(tmp_path):
    return LoopOptions(run_dir=str(tmp_path / "run"), batch_size=2, max_steps=1)


# ------------------------------------------------------------------------------------ render_size
def test_render_size_is_recorded_in_the_run_and_drives_the_crops(tmp_path, demo):
    recipe = RefinerRecipe(backbone=EMBEDDED_BACKBONE, render_size=EMBEDDED_RENDER_SIZE)
    model = create_pose_model(config_from_dict(refiner_config_dict(recipe, _opts(tmp_path), [])))
    assert model.config.render_size == (120, 160)
    save_run_dir(model, tmp_path / "small")
    written = yaml.safe_load((tmp_path / "small" / "config.yaml").read_text())
    assert written["render_size"] == [120, 160]
    loaded = load_pose_model(tmp_path / "small")
    layout = layout_of(loaded)
    assert layout.crop_hw == (120, 160) and layout.n_channels == 27

    # An official-size run writes no render_size key (official config.yaml files have none).
    official = create_pose_model(config_from_dict(refiner_config_dict(RefinerRecipe(), _opts(tmp_path), [])))
    save_run_dir(official, tmp_path / "official")
    assert "render_size" not in yaml.safe_load((tmp_path / "official" / "config.yaml").read_text())
    assert layout_of(load_pose_model(tmp_path / "official")).crop_hw == (240, 320)
    assert not shares_view0_input(dataclasses.replace(layout, n_views=1), layout_of(official))

    # The inputs are built at that size, and K_crop is the official one of the same box at that size:
    # a pixel of the 240 x 320 crop is two of the 120 x 160 crop (u_small + 0.5 = (u + 0.5) / 2).
    batch_data = demo["data"]
    s = batch_data.load(0, np.random.default_rng(0))
    images = torch.from_numpy(s.rgb).permute(2, 0, 1)[None]
    K, TCO = torch.from_numpy(s.K)[None], torch.from_numpy(s.TCO)[None]
    small = build_network_inputs(images, K, TCO, [s.label], demo["mesh_db"], demo["renderer"], layout)
    full = build_network_inputs(images, K, TCO, [s.label], demo["mesh_db"], demo["renderer"], REFINER_RGB_LAYOUT)
    assert small.x.shape == (1, 27, 120, 160) and full.x.shape == (1, 27, 240, 320)
    assert torch.allclose(small.boxes_crop, full.boxes_crop)
    X = TCO[0, :3, 3] + torch.tensor([0.01, -0.02, 0.0])
    uv_small, uv_full = small.K_crop[0] @ X, full.K_crop[0] @ X
    uv_small, uv_full = uv_small[:2] / uv_small[2], uv_full[:2] / uv_full[2]
    assert torch.allclose(uv_small + 0.5, (uv_full + 0.5) / 2, atol=1e-3)
    # The small render is the big one averaged 2 x 2 (same geometry), up to edge pixels.
    mask_small = small.renders[0, 3:6].abs().sum(0) > 0
    mask_full = torch.nn.functional.avg_pool2d((full.renders[0:1, 3:6].abs().sum(1, keepdim=True) > 0).float(), 2)
    agree = ((mask_full[0, 0] > 0.5) == mask_small).float().mean()
    assert mask_small.sum() > 200 and agree > 0.97


@pytest.mark.parametrize("bad", [[120, 150], [24, 32], [120.5, 160], "120x160", [240, 320, 3]])
def test_bad_render_size_is_refused(bad):
    cfg = {"backbone_str": "resnet18", "n_rendered_views": 4, "multiview_type": "TCO+front_3views",
           "render_normals": True, "render_size": bad}
    with pytest.raises(ConfigError, match="render_size"):
        config_from_dict(cfg)


def test_random_model_names_carry_a_crop_size():
    assert parse_random_model("random") == ("vanilla_resnet34", None)
    assert parse_random_model("random:resnet18_width=0.25@120x160") == ("resnet18_width=0.25", (120, 160))
    with pytest.raises(ValueError, match="HxW|<H>x<W>"):
        parse_random_model("random:resnet18@120by160")


def test_a_small_crop_model_runs_the_whole_pipeline():
    ex = bundled_example()
    est = create_estimator(ex.meshes_dir, model=f"random:{EMBEDDED_BACKBONE}@120x160", so3_grid_size=72,
                           num_threads=2)
    assert layout_of(est.coarse_model).crop_hw == (120, 160) and est.refiner_layout.crop_hw == (120, 160)
    assert est.scorer_reads_refiner_input   # the coarse input is view 0 of the refiner's, at the small size too
    out = est.estimate(ex.rgb, ex.K, [(ex.label, ex.box)], n_refiner_iterations=1)
    assert len(out) == 1 and np.isfinite(out[0].TCO).all()


# --------------------------------------------------------------------------------- object regions
def _smooth_image(H, W):
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    return np.stack((0.5 + 0.4 * np.sin(xx / 23.0 + yy / 41.0), 0.5 + 0.4 * np.cos(yy / 19.0),
                     (xx + yy) / (H + W)), -1).astype(np.float32)


@pytest.mark.parametrize("scale_px", [120.0, 40.0, 500.0])   # region at ~1:1, upsampled, area-reduced
def test_crops_of_the_object_region_are_the_crops_of_the_image(demo, scale_px):
    """A render-and-compare crop of a pose near the GT, taken from the cut region with its K, is the crop
    of the whole image: same K_crop, same pixels (up to the second interpolation)."""
    H, W = 480, 640
    rgb = _smooth_image(H, W)
    K = np.array([[600.0, 0, 322.0], [0, 600.0, 236.0], [0, 0, 1]], np.float32)
    z, size = 1.0, scale_px / 600.0                     # an object of `size` metres spans ~scale_px pixels
    TCO = np.eye(4, dtype=np.float32)
    TCO[:3, 3] = (0.02 * z, -0.01 * z, z)
    u, v = K[0, 0] * TCO[0, 3] / z + K[0, 2], K[1, 1] * TCO[1, 3] / z + K[1, 2]
    half = scale_px / 2
    box_obj = np.array([u - half, v - half * 0.8, u + half, v + half * 0.8])
    region_hw = object_region_of(EMBEDDED_RENDER_SIZE)
    region = object_region_box(K, TCO, box_obj, region_hw)
    small, _, _, K2, _ = cut_region(rgb, None, None, K, box_obj.astype(np.float32), region, region_hw)
    assert small.shape == (240, 320, 3)
    # Poses near the GT (the training perturbation), cropped from both.
    g = np.random.default_rng(0)
    TCOs = perturb_poses(torch.from_numpy(TCO)[None].expand(6, 4, 4).clone(), g)
    side = size / 2
    pts = torch.from_numpy(g.uniform(-side, side, (6, 200, 3)).astype(np.float32))
    geo_full = crop_geometry(torch.from_numpy(K)[None].expand(6, 3, 3), TCOs, pts, (H, W), crop_hw=(120, 160))
    geo_small = crop_geometry(torch.from_numpy(K2)[None].expand(6, 3, 3), TCOs, pts, region_hw, crop_hw=(120, 160))
    assert torch.allclose(geo_full.K_crop, geo_small.K_crop, rtol=1e-4, atol=1e-2)
    img_full = torch.from_numpy(rgb).permute(2, 0, 1)[None]
    img_small = torch.from_numpy(small).permute(2, 0, 1)[None]
    crop_full = crop_rgbd(img_full, geo_full.boxes_crop, (120, 160))
    crop_small = crop_rgbd(img_small, geo_small.boxes_crop, (120, 160))
    # Compared on the crop pixels that read the image away from its edge (2 crop pixels): the two codes
    # blend the edge with the zeros outside over different widths.
    seen = crop_rgbd(torch.ones(1, 3, H, W), geo_full.boxes_crop, (120, 160))[:, :1]
    near_edge = torch.nn.functional.max_pool2d((seen < 0.999).float(), 5, stride=1, padding=2)
    inside = near_edge[:, 0] == 0
    diff = (crop_full - crop_small).abs().amax(1)[inside]
    assert inside.float().mean() > 0.15        # (the 500 px object: most of its crops lie outside the image)
    # Aligned: the difference is well below what a shift by half a crop pixel makes on this texture.
    step = (crop_full[..., 1:] - crop_full[..., :-1]).abs().amax(1)[inside[..., 1:]].mean()
    assert float(diff.mean()) < 0.2 * float(step), (float(diff.mean()), float(step))


def test_object_regions_are_cut_once_cached_and_never_changed_by_augmentation(demo):
    root = demo["root"]
    data = BopTrainingData([root], augmentation=AugmentationConfig(), object_region=(240, 320), cache_mb=64)
    rng = np.random.default_rng(0)
    a = data.load(0, rng, instance=data.images[0][3][0])
    assert a.rgb.shape == (240, 320, 3) and a.rgb.dtype == np.float32
    assert len(data._regions.items) == 1
    key = next(iter(data._regions.items))
    cached_rgb = data._regions.items[key][0].copy()
    for _ in range(4):                               # augmented draws: new pixels, same cached region
        data.load(0, rng, instance=data.images[0][3][0])
    assert len(data._regions.items) == 1 and np.array_equal(data._regions.items[key][0], cached_rgb)
    # Without augmentation, the region is the cut of the image (uint8 → [0, 1]) and its K projects the GT
    # object origin where the whole image's K does, in region pixels.
    plain = BopTrainingData([root], augmentation=None, object_region=(240, 320))
    full = BopTrainingData([root], augmentation=None)
    inst = plain.images[0][3][0]
    s, f = plain.load(0, rng, instance=inst), full.load(0, rng, instance=inst)
    assert np.array_equal(s.TCO, f.TCO) and s.label == f.label
    t = f.TCO[:3, 3]
    uv_s, uv_f = s.K @ t, f.K @ t
    region = object_region_box(f.K, f.TCO, np.array([0, 0, 1, 1.0]), (240, 320))  # only its centre matters here
    assert np.allclose(uv_s[:2] / uv_s[2], [160.0, 120.0], atol=2.0)   # the region is centred on it
    assert abs((region[0] + region[2]) / 2 - uv_f[0] / uv_f[2]) < 1e-3
    # Cache off: nothing kept.
    assert len(plain._regions.items) == 0


# ------------------------------------------------------------------------------ precision + bench
def test_auto_precision_is_bf16_only_where_the_cpu_runs_it():
    mode = Precision("auto", torch.device("cpu")).mode
    assert mode == ("bf16" if cpu_has_fast_bf16() else "off")
    assert Precision("bf16", torch.device("cpu")).mode == "bf16"


def test_training_benchmark_reports_its_recipe_and_the_step_parts():
    import argparse

    from megapose_core.benchmarks import train as bench
    p = argparse.ArgumentParser()
    bench.add_arguments(p)
    out = bench.run(p.parse_args(["--steps", "1", "--repeats", "1", "--warmup", "1", "--batch-size", "2",
                                  "--coarse-batch-size", "1", "--no-data-generation", "--threads", "2"]))
    assert out["backbone"] == EMBEDDED_BACKBONE and out["render_size"] == [120, 160]
    assert out["object_region"] == [240, 320] and out["amp"] in ("off", "bf16")
    assert out["cpu_flags"] in ("avx512_bf16", "avx2", "")
    for key in ("refiner_train_samples_per_s", "refiner_train_sample_iterations_per_s", "coarse_train_samples_per_s"):
        assert out[key] > 0 and out[key + "_median"] > 0
    assert out["refiner_train_sample_iterations_per_s"] > out["refiner_train_samples_per_s"]   # 1 vs 3 iterations
    assert set(out["refiner_step_ms"]) == {"data", "inputs", "network"}
    assert all(v > 0 for v in out["refiner_step_ms"].values())


# ------------------------------------------------------------------ resumable sessions, held-out curves
def test_a_session_stops_early_and_the_run_resumes_on_schedule(demo, tmp_path):
    from megapose_core.training.refiner_training import train_refiner
    data = BopTrainingData([demo["root"]], augmentation=None, object_region=(240, 320), cache_mb=16)
    opts = LoopOptions(run_dir=str(tmp_path / "run"), batch_size=2, max_minutes=30, session_minutes=0.0,
                       log_every=1, tensorboard=False)
    recipe = RefinerRecipe(backbone=EMBEDDED_BACKBONE, render_size=EMBEDDED_RENDER_SIZE, n_iterations=1)
    first = train_refiner(data, recipe, opts, renderer=demo["renderer"])
    assert first.steps == 0 and (tmp_path / "run" / "training_state.pth.tar").is_file()   # stopped at once
    second = train_refiner(data, recipe, dataclasses.replace(opts, session_minutes=None, max_steps=2),
                           renderer=demo["renderer"])
    assert second.resumed and second.steps == 2
    written = yaml.safe_load((tmp_path / "run" / "config.yaml").read_text())
    assert written["render_size"] == [120, 160] and written["object_region"] == [240, 320]


def test_held_out_curves_of_a_refiner_and_a_coarse_run(demo, tmp_path):
    from megapose_core.training.coarse_training import CoarseRecipe, train_coarse
    from megapose_core.training.holdout_eval import evaluate_run, read_rows
    from megapose_core.training.refiner_training import train_refiner
    meshes = procedural_meshes(3, seed=4)
    root = demo["root"]
    write_demo_bop_dataset(root, demo["renderer"], meshes, n_scenes=1, images_per_scene=2, objects_per_image=2,
                           hw=(480, 640), seed=9, split="holdout_synt")
    with pytest.raises(Exception, match="held-out"):      # never trained on
        BopTrainingData([root / "holdout_synt"])
    data = BopTrainingData([root], augmentation=None, object_region=(240, 320))
    for kind, train, recipe in (("refiner", train_refiner, RefinerRecipe(backbone=EMBEDDED_BACKBONE, n_iterations=1,
                                                                         render_size=EMBEDDED_RENDER_SIZE)),
                                ("coarse", train_coarse, CoarseRecipe(backbone=EMBEDDED_BACKBONE,
                                                                      render_size=EMBEDDED_RENDER_SIZE))):
        run = tmp_path / kind
        train(data, recipe, LoopOptions(run_dir=str(run), batch_size=2, max_steps=1, tensorboard=False),
              renderer=demo["renderer"])
        row = evaluate_run(run, [root], n_samples=4, renderer=demo["renderer"])
        assert row["n"] == 4 and row["step"] == 1
        if kind == "refiner":
            # The start is the training perturbation (15 deg per Euler angle: ~20-30 deg in all).
            assert 5 < row["rot_deg_start"] < 60 and row["trans_mm_start"] > 5
            assert all(np.isfinite(row[k]) for k in ("rot_deg_it1", "rot_deg_it5", "trans_mm_it5"))
        else:
            assert 0 <= row["top1"] <= 1 and row["chance"] == pytest.approx(1 / 6)
        again = evaluate_run(run, [root], n_samples=4, renderer=demo["renderer"])
        assert again == row                                  # a fixed set: the same numbers
        assert len(read_rows(run / "holdout.csv")) == 1      # one row per step
        assert (run / "holdout_curves.png").stat().st_size > 5000


# ------------------------------------------------------------------------- data without pybullet
def test_stable_placement_rests_objects_side_by_side():
    import trimesh

    from megapose_core.training.synthetic.physics import place_stable
    rng = np.random.default_rng(0)
    hulls = [np.asarray(trimesh.creation.box(extents=e).vertices) for e in ([0.1, 0.05, 0.02], [0.03, 0.03, 0.12])]
    hulls.append(np.asarray(trimesh.creation.icosphere(radius=0.04).vertices))
    poses, _ = place_stable(hulls, rng)
    footprints = []
    for T, h in zip(poses, hulls):
        assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)
        moved = h @ T[:3, :3].T + T[:3, 3]
        assert abs(moved[:, 2].min()) < 1e-9                 # resting on the floor
        footprints.append((0.5 * (moved[:, :2].min(0) + moved[:, :2].max(0)), moved))
    # A flat box lies flat (its stable pose), the tall one on a side or standing (any stable face).
    box_height = np.ptp((hulls[0] @ poses[0][:3, :3].T)[:, 2])
    assert box_height == pytest.approx(0.02, abs=1e-6)
    for i in range(3):
        for j in range(i + 1, 3):
            ci, mi = footprints[i]
            cj, mj = footprints[j]
            ri = np.linalg.norm(mi[:, :2] - ci, axis=1).max()
            rj = np.linalg.norm(mj[:, :2] - cj, axis=1).max()
            assert np.linalg.norm(ci - cj) >= ri + rj - 1e-9    # footprints do not overlap


def test_synthetic_scenes_without_a_physics_engine(tmp_path, monkeypatch):
    import builtins
    import json

    from megapose_core.training.synthetic import SyntheticConfig, generate_dataset
    from megapose_core.training.synthetic.catalog import ObjectCatalog
    real_import = builtins.__import__

    def no_pybullet(name, *a, **k):
        if name.split(".")[0] in ("pybullet", "pybullet_data"):
            raise ImportError(f"no module named {name} (test)")
        return real_import(name, *a, **k)
    monkeypatch.setattr(builtins, "__import__", no_pybullet)
    config = SyntheticConfig(seed=3, images_per_scene=1, resolution=(120, 160), max_objects=4, max_distractors=1,
                             n_floors=2, shadow_map_size=64, placement="stable", n_procedural=40)
    assert all(s.source == "procedural" for s in ObjectCatalog(n_procedural=40).specs.values())
    stats = generate_dataset(tmp_path / "synt", 2, config, progress=False)
    assert stats["scenes_generated"] == 2
    saved = json.loads((tmp_path / "synt" / "train_synt" / "synt_config.json").read_text())
    assert saved["placement"] == "stable"
    data = BopTrainingData([tmp_path / "synt"], augmentation=None)
    assert len(data) >= 1
    # The default (physics) writes no placement key: datasets made before the option still match.
    assert "placement" not in SyntheticConfig().to_dict()


# --------------------------------------------------------------- the device script, on the CPU
def test_device_training_script_runs_end_to_end_on_the_cpu(tmp_path, lmo_dir):
    import json
    import os
    import subprocess
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    out = tmp_path / "out"
    env = dict(os.environ, OUT=str(out))
    proc = subprocess.run(["bash", str(root / "scripts" / "train_device.sh"), "--device", "cpu", "--budget-minutes",
                           "0.5", "--lmo", str(lmo_dir)], env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads((out / "result.json").read_text())
    for key in ("samples_seen", "refiner_samples_per_s", "ar", "baseline_ar", "n_targets"):
        assert key in result, key
    assert result["samples_seen"] > 0 and result["refiner_samples_per_s"] > 0 and result["n_targets"] > 0
    assert 0 <= result["ar"] <= 1 and 0 < result["baseline_ar"] < 1
    assert result["data"]["images"] > 0 and result["coarse_samples_seen"] > 0
    for kind in ("refiner", "coarse"):
        ckpt = torch.load(out / kind / "checkpoint.pth.tar", weights_only=True)
        assert ckpt["state_dict"]["backbone.conv1.weight"].dtype == torch.float16
        model = load_pose_model(out / kind)
        assert model.kind == kind and layout_of(model).crop_hw == (120, 160)
    files = [p for p in out.rglob("*") if p.is_file()]
    assert len(files) <= 8          # what a device call can bring back
