"""Training recipes: losses, perturbations, augmentations, BOP samples, short runs, DDP, run folders.

Data: a tiny BOP dataset of 3 procedural objects, rendered and composited here with the project
renderer (never the evaluation objects).
"""
import csv
import math
import os
import socket
import time

import numpy as np
import pytest
import torch

from megapose_core.geometry.rotations import rotvec_to_rotmat
from megapose_core.geometry.transforms import make_T
from megapose_core.inference.network_inputs import REFINER_RGB_LAYOUT, build_network_inputs
from megapose_core.inference.stages import Observation, layout_of, refine_poses, score_poses
from megapose_core.meshes import MeshDatabase
from megapose_core.models import config_for_channels, create_pose_model, load_pose_model
from megapose_core.training import augmentation as aug
from megapose_core.training.bop_samples import (BopTrainingData, BopTrainingDataError, SurfacePoints,
                                                batch_iterator, possible_gt, procedural_meshes, resize_observation,
                                                symmetry_poses, write_demo_bop_dataset)
from megapose_core.training.coarse_training import CoarseRecipe, train_coarse
from megapose_core.training.distributed import LoopOptions, Precision, StepContext, process_renderer
from megapose_core.training.losses import (coarse_loss, pose_distance_symmetric, refiner_loss,
                                           refiner_target_outputs)
from megapose_core.training.perturbation import (coarse_candidates, perturb_poses, sample_coarse_hypotheses,
                                                 sphere_26_offsets)
from megapose_core.training.refiner_training import (RefinerRecipe, RefinerStep, init_pose_head_identity,
                                                     refiner_config_dict, train_refiner)

IDENTITY_OUT = torch.tensor([1.0, 0, 0, 0, 1, 0, 0, 0, 1])


# ----------------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    meshes = procedural_meshes(3, seed=1)
    renderer = process_renderer(MeshDatabase(meshes))
    root = write_demo_bop_dataset(tmp_path_factory.mktemp("bop") / "synt", renderer, meshes, n_scenes=2,
                                  images_per_scene=3, objects_per_image=2, hw=(240, 320), seed=3)
    data = BopTrainingData([root], augmentation=None)
    mesh_db = data.mesh_database()
    renderer.add_meshes(mesh_db)
    return {"root": root, "data": data, "mesh_db": mesh_db, "renderer": renderer}


def _poses(n, seed=0):
    g = torch.Generator().manual_seed(seed)
    R = rotvec_to_rotmat(torch.randn(n, 3, generator=g) * 2)
    t = torch.stack((torch.rand(n, generator=g) * 0.2 - 0.1, torch.rand(n, generator=g) * 0.2 - 0.1,
                     0.4 + torch.rand(n, generator=g) * 0.4), -1)
    return make_T(R, t)


def _K_crop(n):
    K = torch.tensor([[600.0, 0, 159.5], [0, 600.0, 119.5], [0, 0, 1]])
    return K.expand(n, 3, 3).clone()


# ------------------------------------------------------------------------------------- losses
def test_refiner_loss_zero_at_gt_and_grows_with_perturbation():
    B = 8
    TCO_gt = _poses(B)
    pts = torch.randn(B, 500, 3) * 0.03
    K = _K_crop(B)
    possible = TCO_gt[:, None]
    losses = []
    for scale in (0.0, 0.25, 0.5, 1.0, 2.0):
        rng = np.random.default_rng(0)
        TCO_in = perturb_poses(TCO_gt, rng, (15 * scale,) * 3, (0.01 * scale, 0.01 * scale, 0.05 * scale))
        tCR = TCO_in[:, :3, 3]
        exact = refiner_target_outputs(TCO_gt, TCO_in, K, tCR)
        loss0, _ = refiner_loss(possible, TCO_in, exact, K, pts, tCR)
        assert float(loss0.max()) < 1e-5                              # the exact update: zero loss
        ident, terms = refiner_loss(possible, TCO_in, IDENTITY_OUT.expand(B, 9), K, pts, tCR)
        assert set(terms) == {"loss_orn", "loss_xy", "loss_z"}
        assert torch.allclose(ident, sum(terms.values()))
        losses.append(float(ident.mean()))
    assert losses[0] < 1e-6
    assert all(a < b for a, b in zip(losses, losses[1:])), losses


def test_refiner_loss_terms_are_disentangled_and_symmetric():
    B = 4
    TCO_gt = _poses(B, 1)
    pts = torch.randn(B, 300, 3) * 0.03
    K = _K_crop(B)
    TCO_in = perturb_poses(TCO_gt, np.random.default_rng(1))
    tCR = TCO_in[:, :3, 3]
    exact = refiner_target_outputs(TCO_gt, TCO_in, K, tCR)
    wrong_z = exact.clone()
    wrong_z[:, 8] *= 1.1
    _, terms = refiner_loss(TCO_gt[:, None], TCO_in, wrong_z, K, pts, tCR)
    assert float(terms["loss_orn"].max()) < 1e-5 and float(terms["loss_xy"].max()) < 1e-5
    assert float(terms["loss_z"].min()) > 1e-3
    # A symmetric object: the pose GT·S is as good as the GT (min over symmetries).
    S = make_T(rotvec_to_rotmat(torch.tensor([[0, 0, math.pi]])).expand(B, 3, 3), torch.zeros(B, 3))
    possible = torch.stack((TCO_gt, TCO_gt @ S), dim=1)
    d, idx = pose_distance_symmetric(possible, TCO_gt @ S, pts)
    assert float(d.max()) < 1e-6 and (idx == 1).all()
    d_nosym, _ = pose_distance_symmetric(TCO_gt[:, None], TCO_gt @ S, pts)
    assert float(d_nosym.min()) > 1e-3


def test_coarse_loss_is_bce():
    logits = torch.tensor([[3.0, -2.0, 0.0]])
    labels = torch.tensor([[1.0, 0.0, 1.0]])
    expected = -torch.log(torch.sigmoid(torch.tensor([3.0, 2.0, 0.0])))
    assert torch.allclose(coarse_loss(logits, labels)[0], expected, atol=1e-6)


# ------------------------------------------------------------------------------ perturbations
def test_perturbation_matches_official_statistics_and_is_seeded():
    TCO = _poses(1).expand(4000, 4, 4)
    a = perturb_poses(TCO, np.random.default_rng(5))
    b = perturb_poses(TCO, np.random.default_rng(5))
    assert torch.equal(a, b)
    dt = (a[:, :3, 3] - TCO[:, :3, 3]).std(0)
    assert torch.allclose(dt, torch.tensor([0.01, 0.01, 0.05]), rtol=0.08)
    # R' = R · R_noise: the noise is a rotation in the object frame of ~15 deg per Euler angle.
    Rn = TCO[:, :3, :3].transpose(-1, -2) @ a[:, :3, :3]
    angle = torch.rad2deg(torch.arccos(((Rn.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)))
    assert 20 < float(angle.mean()) < 30          # |N(0, 15 deg)^3| ~ 24 deg on average


def test_coarse_candidates_cube_cameras():
    assert len(sphere_26_offsets()) == 26 and sphere_26_offsets()[0] == (0.0, 0.0, 0.0)
    TCO = perturb_poses(_poses(3, 2), np.random.default_rng(0))
    cands = coarse_candidates(TCO)
    assert cands.shape == (3, 104, 4, 4)
    assert torch.allclose(cands[:, 0], TCO, atol=1e-5)                  # the positive is T' itself
    assert torch.allclose(cands[:, :, :3, 3], TCO[:, None, :3, 3].expand(3, 104, 3), atol=1e-6)
    R0 = cands[:, :1, :3, :3]
    rel = R0.transpose(-1, -2) @ cands[:, :, :3, :3]
    ang = torch.rad2deg(torch.arccos(((rel.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)))
    assert float(ang[:, 1:].min()) > 40                                # negatives: other viewpoints
    official = coarse_candidates(TCO, placement="principal_point")
    assert torch.allclose(official[:, :, :2, 3], torch.zeros(3, 104, 2), atol=1e-6)   # on the optical axis
    assert torch.allclose(official[:, 0, 2, 3], TCO[:, :3, 3].norm(dim=-1), atol=1e-6)
    hyps, labels, ids = sample_coarse_hypotheses(TCO.repeat(200, 1, 1), np.random.default_rng(0))
    assert hyps.shape == (600, 6, 4, 4) and labels.shape == (600, 6)
    assert torch.equal(labels, torch.from_numpy((ids == 0).astype(np.float32)))
    frac = float(labels.max(1).values.mean())
    assert 0.6 < frac < 0.85                                            # official ~0.72 of samples


# ------------------------------------------------------------------------------ augmentations
def test_augmentations_keep_shapes_ranges_and_are_seedable():
    rng = np.random.default_rng(0)
    rgb = rng.random((60, 80, 3)).astype(np.float32)
    depth = (0.5 + rng.random((60, 80)) * 0.2).astype(np.float32)
    mask = np.zeros((60, 80), bool)
    mask[20:40, 30:50] = True
    cfg = aug.AugmentationConfig(rgb_group_p=1.0, background_p=1.0, cutout_p=1.0, depth=True, depth_group_p=1.0)
    A = aug.ObservationAugmentation(cfg)
    outs = [A(rgb, depth, mask, np.array([30, 20, 50, 40]), np.random.default_rng(s)) for s in (7, 7, 8)]
    for r, d in outs:
        assert r.shape == rgb.shape and r.dtype == np.float32 and 0 <= r.min() and r.max() <= 1
        assert d.shape == depth.shape and d.dtype == np.float32 and d.min() >= 0
    assert np.array_equal(outs[0][0], outs[1][0]) and np.array_equal(outs[0][1], outs[1][1])
    assert not np.array_equal(outs[0][0], outs[2][0])
    ident, d = aug.ObservationAugmentation(aug.AugmentationConfig.disabled())(rgb, depth, mask, None,
                                                                             np.random.default_rng(0))
    assert np.array_equal(ident, rgb) and np.array_equal(d, depth)
    # Pillow semantics: factor 1 is the identity, brightness 0 is black, colour 0 is grey.
    assert np.allclose(aug.adjust_contrast(rgb, 1.0), rgb, atol=1e-6)
    assert np.allclose(aug.adjust_sharpness(rgb, 1.0), rgb, atol=1e-6)
    assert aug.adjust_brightness(rgb, 0.0).max() == 0
    g = aug.adjust_color(rgb, 0.0)
    assert np.allclose(g[..., 0], g[..., 1]) and np.allclose(g[..., 1], g[..., 2])


# ------------------------------------------------------------------------------------ samples
def test_bop_samples(demo, tmp_path):
    data = demo["data"]
    assert len(data) == 6 and len(data.labels) == 3
    batch = next(batch_iterator(data, 3, seed=0))
    assert batch.images.shape == (3, 3, 240, 320) and batch.TCO.shape == (3, 4, 4)
    assert 0 <= float(batch.images.min()) and float(batch.images.max()) <= 1
    # The GT pose projects into its visible box.
    for b in range(3):
        uv = batch.K[b] @ batch.TCO[b, :3, 3]
        u, v = float(uv[0] / uv[2]), float(uv[1] / uv[2])
        x1, y1, x2, y2 = batch.boxes[b].tolist()
        assert x1 - 30 <= u <= x2 + 30 and y1 - 30 <= v <= y2 + 30
    depth_data = BopTrainingData([demo["root"]], load_depth=True,
                                 augmentation=aug.AugmentationConfig(depth=True))
    s = depth_data.load(0, np.random.default_rng(0))
    assert s.depth is not None and s.depth.shape == (240, 320)
    assert torch.equal(possible_gt(batch.TCO, [data.symmetries(l) for l in batch.labels])[:, 0], batch.TCO)
    sym = symmetry_poses({"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]})
    assert sym.shape == (32, 4, 4) and np.allclose(sym[0], np.eye(4))
    pts = SurfacePoints(demo["mesh_db"]).sample(batch.labels, 2000, np.random.default_rng(0))
    assert pts.shape == (3, 2000, 3)
    lmo = tmp_path / "lmo"
    lmo.mkdir()
    with pytest.raises(BopTrainingDataError, match="evaluation dataset"):
        BopTrainingData([lmo])


@pytest.mark.parametrize("src_hw", [(480, 640), (400, 640)])
def test_resize_keeps_the_projection(src_hw):
    H, W = src_hw
    K = np.array([[500.0, 0, W / 2 - 3], [0, 500.0, H / 2 + 4], [0, 0, 1]], np.float32)
    X = np.array([0.03, -0.02, 0.5])
    uv = K @ X
    u, v = uv[0] / uv[2], uv[1] / uv[2]
    rgb = np.zeros((H, W, 3), np.float32)
    yy, xx = np.mgrid[0:H, 0:W]
    rgb[..., 0] = np.exp(-((xx - u) ** 2 + (yy - v) ** 2) / (2 * 6.0 ** 2))
    out, _, _, K2, _ = resize_observation(rgb, None, None, K, np.zeros(4, np.float32), (240, 320))
    w = out[..., 0] / out[..., 0].sum()
    yy2, xx2 = np.mgrid[0:240, 0:320]
    uv2 = K2 @ X
    assert abs((w * xx2).sum() - uv2[0] / uv2[2]) < 0.05 and abs((w * yy2).sum() - uv2[1] / uv2[2]) < 0.05


# --------------------------------------------------------------------------- short training run
def test_short_refiner_training_lowers_the_loss(demo, monkeypatch):
    data, mesh_db, renderer = demo["data"], demo["mesh_db"], demo["renderer"]
    # Same batch and perturbation every step: the render-and-compare inputs repeat, render them once.
    from megapose_core.training import refiner_training
    cache = {}

    def cached_inputs(images, K, TCO, *args, **kwargs):
        key = TCO.numpy().tobytes()
        if key not in cache:
            cache[key] = build_network_inputs(images, K, TCO, *args, **kwargs)
        return cache[key]

    monkeypatch.setattr(refiner_training, "build_network_inputs", cached_inputs)
    torch.manual_seed(0)
    model = create_pose_model(config_for_channels("refiner", 27, "vanilla_resnet18"))
    init_pose_head_identity(model)
    model.train()
    opt = torch.optim.Adam(model.parameters(), lr=3e-4)
    recipe = RefinerRecipe(n_iterations=1, add_iteration_fraction=0, random_ambient_light=False)
    step = RefinerStep(recipe, data, mesh_db, renderer, REFINER_RGB_LAYOUT)
    batch = next(batch_iterator(data, 2, seed=1))
    precision = Precision("bf16", torch.device("cpu"))
    losses = []
    for _ in range(8):
        opt.zero_grad()
        out = step(StepContext(model, precision, np.random.default_rng(0), 0.0, torch.device("cpu")), batch)
        opt.step()
        losses.append(out["loss"])
    assert np.mean(losses[-3:]) < 0.75 * losses[0], losses
    assert len(cache) == 1


# ------------------------------------------------------------------------------------------ DDP
def _ddp_worker(rank, world, port, path):
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world),
                      LOCAL_RANK=str(rank), LOCAL_WORLD_SIZE=str(world))
    from megapose_core.training.distributed import cleanup_distributed, init_distributed, wrap_ddp
    ctx = init_distributed("cpu", threads=1)
    d = torch.load(path)
    torch.manual_seed(0)
    model = create_pose_model(config_for_channels("refiner", 27, "vanilla_resnet18")).train()
    ddp = wrap_ddp(model, ctx)
    sctx = StepContext(ddp, Precision("off", ctx.device), np.random.default_rng(0), 0.0, ctx.device)
    for it in range(2):   # two accumulated iterations (no_sync on the first), as the refiner does
        sl = slice(2 * rank, 2 * rank + 2)
        out = ddp(d["x"][it][sl])
        loss, _ = refiner_loss(d["possible"][sl], d["TCO"][sl], out, d["K"][sl], d["points"][sl], d["tCR"][sl])
        sctx.backward(loss.mean() / 2, last=it == 1)
    if rank == 0:
        torch.save({k: p.grad.clone() for k, p in model.named_parameters()}, path.replace(".pt", "_grads.pt"))
    cleanup_distributed()


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_ddp_two_gloo_processes_give_single_process_gradients(tmp_path):
    g = torch.Generator().manual_seed(0)
    B = 4
    TCO = _poses(B, 3)
    d = {"x": [torch.rand(B, 27, 64, 80, generator=g) for _ in range(2)], "TCO": TCO, "K": _K_crop(B),
         "tCR": TCO[:, :3, 3].clone(), "possible": perturb_poses(TCO, np.random.default_rng(0))[:, None],
         "points": torch.randn(B, 200, 3, generator=g) * 0.03}
    path = str(tmp_path / "ddp.pt")
    torch.save(d, path)
    ctx = torch.multiprocessing.start_processes(_ddp_worker, args=(2, _free_port(), path), nprocs=2, join=False,
                                                start_method="spawn")
    deadline = time.time() + 120
    while not ctx.join(timeout=1):
        if time.time() > deadline:
            for p in ctx.processes:
                p.kill()
            pytest.fail("DDP workers did not finish within 120 s")
    ddp_grads = torch.load(path.replace(".pt", "_grads.pt"))
    # One process, same batch: each rank's half is its own forward (its own BatchNorm statistics),
    # the gradient is the mean of the halves, accumulated over the two iterations.
    torch.manual_seed(0)
    model = create_pose_model(config_for_channels("refiner", 27, "vanilla_resnet18")).train()
    for it in range(2):
        for half in range(2):
            sl = slice(2 * half, 2 * half + 2)
            loss, _ = refiner_loss(d["possible"][sl], d["TCO"][sl], model(d["x"][it][sl]), d["K"][sl],
                                   d["points"][sl], d["tCR"][sl])
            (loss.mean() / 4).backward()
    worst = max(float((p.grad - ddp_grads[k]).abs().max() / (p.grad.abs().max() + 1e-12))
                for k, p in model.named_parameters())
    assert worst < 1e-4, worst


# ---------------------------------------------------------------------------------- run folders
def test_run_folders_load_resume_and_run_in_the_pipeline(demo, tmp_path):
    data, mesh_db, renderer = demo["data"], demo["mesh_db"], demo["renderer"]
    run = tmp_path / "refiner-run"
    opts = LoopOptions(run_dir=str(run), batch_size=2, max_steps=1, log_every=1, epoch_size=2,
                       checkpoint_dtype="float32", tensorboard=False)
    recipe = RefinerRecipe(n_iterations=2, add_iteration_fraction=0)
    res = train_refiner(data, recipe, opts, renderer=renderer)
    assert res.steps == 1 and res.epochs == 1 and not res.resumed
    for name in ("config.yaml", "checkpoint.pth.tar", "log.csv", "log.txt", "loss_curves.png",
                 "training_state.pth.tar"):
        assert (run / name).is_file(), name
    loaded = load_pose_model(run)
    assert loaded.kind == "refiner" and loaded.epoch == 1 and loaded.n_input_channels == 27
    state = torch.load(run / "training_state.pth.tar", weights_only=True)
    twin = create_pose_model(loaded.config)
    twin.load_state_dict(state["model"])
    twin.eval()
    x = torch.rand(2, 27, 120, 160)
    with torch.no_grad():
        assert torch.equal(loaded(x), twin(x))
    # Resume: one more step continues the counters and the CSV.
    res2 = train_refiner(data, recipe, LoopOptions(**{**opts.__dict__, "max_steps": 2}), renderer=renderer)
    assert res2.resumed and res2.steps == 2 and res2.epochs == 2
    steps = [int(float(r["step"])) for r in csv.DictReader(open(run / "log.csv"))]
    assert steps == [1, 2]
    # The trained refiner runs in the inference stages, as an official one does.
    batch = next(batch_iterator(data, 2, seed=2))
    obs = Observation(batch.images, batch.K)
    history = refine_poses(loaded, obs, torch.arange(2), batch.TCO, batch.labels, mesh_db, renderer, n_iterations=1)
    assert len(history) == 2 and torch.isfinite(history[-1]).all()

    # Coarse: float16 checkpoint (the default), loads into float32 and scores poses.
    crun = tmp_path / "coarse-run"
    copts = LoopOptions(run_dir=str(crun), batch_size=2, max_steps=1, log_every=1, epoch_size=100, tensorboard=False)
    train_coarse(data, CoarseRecipe(n_hypotheses=3), copts, renderer=renderer)
    coarse = load_pose_model(crun)
    assert coarse.kind == "coarse" and layout_of(coarse).n_channels == 9
    assert next(coarse.parameters()).dtype == torch.float32
    ckpt = torch.load(crun / "checkpoint.pth.tar", weights_only=True)
    assert set(ckpt) == {"state_dict", "epoch"} and ckpt["state_dict"]["backbone.conv1.weight"].dtype == torch.float16
    logits = score_poses(coarse, obs, torch.arange(2), batch.TCO, batch.labels, mesh_db, renderer)
    assert logits.shape == (2,) and torch.isfinite(logits).all()
    cfg = refiner_config_dict(recipe, opts, ["x"])
    assert cfg["init_euler_deg_std"] == [15.0, 15.0, 15.0] and cfg["init_trans_std"] == [0.01, 0.01, 0.05]


def test_vxvy_output_scale_is_folded_into_saved_checkpoints(tmp_path):
    """Training may scale the vx, vy outputs; the saved run folder is a plain network with the same forward."""
    from megapose_core.models import random_pose_model
    from megapose_core.training.distributed import save_checkpoint
    net = random_pose_model("refiner", seed=0, backbone_str="resnet18_width=0.25").eval()
    x = torch.rand(2, net.n_input_channels, 240, 320)
    with torch.no_grad():
        plain = net(x)
        scale = [1.0] * 9
        scale[6] = scale[7] = 20.0
        net.set_pose_output_scale(scale)
        scaled = net(x)
        assert torch.allclose(scaled[:, 6:8], 20 * plain[:, 6:8], rtol=1e-5, atol=1e-5)
        assert torch.allclose(scaled[:, [0, 1, 2, 3, 4, 5, 8]], plain[:, [0, 1, 2, 3, 4, 5, 8]])
        save_checkpoint(net, tmp_path / "run", net.config, epoch=1, dtype="float32")
        loaded = load_pose_model(tmp_path / "run")
        assert loaded.pose_output_scale is None and net.pose_output_scale is not None   # the original keeps training
        assert torch.allclose(loaded(x), scaled, rtol=1e-4, atol=1e-4)
    with pytest.raises(ValueError, match="9 positive"):
        net.set_pose_output_scale([1.0, 2.0])
