"""MegaPose networks and the official checkpoint loader (megapose_core.models)."""
from __future__ import annotations

import copy
import os
import pickle
import textwrap
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
import yaml

from megapose_core.models import (
    NAMED_MODELS,
    CheckpointMismatchError,
    ModelsNotFoundError,
    PlainYamlLoader,
    UnsafeCheckpointError,
    check_update_config,
    create_pose_model,
    config_for_channels,
    get_named_model,
    infer_backbone_str,
    load_named_model,
    load_pose_model,
    parse_config_yaml,
    random_pose_model,
    resolve_named_model,
    save_run_dir,
)

H, W = 240, 320


def _randomize_bn(model: torch.nn.Module, seed: int = 0) -> torch.nn.Module:
    """Non-trivial BatchNorm statistics, so that eval-mode BN is really exercised."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                n = m.num_features
                m.weight.copy_(0.5 + 0.5 * torch.rand(n, generator=g))
                m.bias.copy_(0.1 * torch.randn(n, generator=g))
                m.running_mean.copy_(0.1 * torch.randn(n, generator=g))
                m.running_var.copy_(0.5 + torch.rand(n, generator=g))
                m.num_batches_tracked.fill_(7)
    return model


def _forward(model, x):
    with torch.no_grad():
        return model(x)


def _write_run(run_dir: Path, config_text: str, state_dict: dict, epoch=12) -> Path:
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config.yaml").write_text(textwrap.dedent(config_text))
    torch.save({"state_dict": state_dict, "epoch": epoch}, run_dir / "checkpoint.pth.tar")
    return run_dir


# --------------------------------------------------------------------------------------------------
# Shapes and keys
# --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "kind,channels,out_dim",
    [("coarse", 9, 1), ("refiner", 27, 9), ("refiner", 32, 9), ("coarse", 32, 1), ("refiner", 9, 9)],
)
def test_output_shapes(kind, channels, out_dim):
    model = random_pose_model(kind, channels, seed=1)
    assert model.kind == kind and model.n_input_channels == channels and not model.training
    y = _forward(model, torch.rand(2, channels, H, W))
    assert y.shape == (2, out_dim) and y.dtype == torch.float32 and torch.isfinite(y).all()
    with pytest.raises(ValueError, match=f"\\[B, {channels}, H, W\\]"):
        _forward(model, torch.rand(1, channels + 1, H, W))


def test_released_layouts():
    layouts = (("coarse", 9), ("refiner", 27), ("refiner", 32))
    coarse, rgb, rgbd = (config_for_channels(kind, c) for kind, c in layouts)
    assert (coarse.n_rendered_views, coarse.render_normals, coarse.multiview_type) == (1, True, "1view_TCO")
    assert coarse.remove_TCO_rendering and coarse.predict_rendered_views_logits and not coarse.predict_pose_update
    assert (rgb.n_rendered_views, rgb.multiview_type, rgb.render_normals, rgb.input_depth) == (4, "TCO+front_3views", True, False)
    assert (rgbd.input_depth, rgbd.render_depth, rgbd.n_rendered_views) == (True, True, 4)
    assert rgbd.depth_normalization_type == "tCR_scale_clamp_center"
    assert [c.formula_input_channels for c in (coarse, rgb, rgbd)] == [9, 27, 32]


def _spec_vanilla_resnet34_keys(c_in: int, head: str) -> dict:
    """Key → shape of backbone vanilla_resnet34 + head, enumerated from the spec (§3.2)."""
    keys = {}

    def bn(prefix, n):
        for s in ("weight", "bias", "running_mean", "running_var"):
            keys[f"{prefix}.{s}"] = (n,)
        keys[f"{prefix}.num_batches_tracked"] = ()

    keys["backbone.conv1.weight"] = (64, c_in, 7, 7)
    bn("backbone.bn1", 64)
    in_w = 64
    for layer, (n_blocks, w) in enumerate(zip((3, 4, 6, 3), (64, 128, 256, 512)), start=1):
        for b in range(n_blocks):
            p = f"backbone.layer{layer}.{b}"
            keys[f"{p}.conv1.weight"] = (w, in_w if b == 0 else w, 3, 3)
            bn(f"{p}.bn1", w)
            keys[f"{p}.conv2.weight"] = (w, w, 3, 3)
            bn(f"{p}.bn2", w)
            if b == 0 and layer > 1:
                keys[f"{p}.downsample.0.weight"] = (w, in_w, 1, 1)
                bn(f"{p}.downsample.1", w)
        in_w = w
    keys["backbone.fc.weight"] = (512, 512)
    keys["backbone.fc.bias"] = (512,)
    n_out = 1 if head == "views_logits_head" else 9
    keys[f"{head}.weight"] = (n_out, 512)
    keys[f"{head}.bias"] = (n_out,)
    return keys


@pytest.mark.parametrize("kind,c_in,head", [("coarse", 9, "views_logits_head"), ("refiner", 32, "pose_fc")])
def test_vanilla_resnet34_state_dict_matches_spec(kind, c_in, head):
    with torch.device("meta"):
        model = create_pose_model(config_for_channels(kind, c_in))
    got = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    expected = _spec_vanilla_resnet34_keys(c_in, head)
    assert got == expected
    assert len(got) == 220  # 218 backbone keys (36 BatchNorms × 5 + 36 convs + fc × 2) + 2 head keys
    assert sum(not k.endswith("num_batches_tracked") for k in got) == 184
    # Spot checks, literally from the spec.
    assert got["backbone.layer2.0.downsample.0.weight"] == (128, 64, 1, 1)
    assert got["backbone.layer3.5.conv2.weight"] == (256, 256, 3, 3)
    assert got["backbone.layer4.0.conv1.weight"] == (512, 256, 3, 3)
    assert "backbone.layer1.0.downsample.0.weight" not in got
    assert not any(k.startswith(("heads", "renderer", "mesh_db")) for k in got)


def test_wide_resnet_keys():
    with torch.device("meta"):
        model = create_pose_model(config_for_channels("refiner", 27, "resnet34_width=2"))
    sd = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    assert sd["backbone.conv1.weight"] == (128, 27, 5, 5)
    assert sd["backbone.layer2.0.downsample.weight"] == (256, 128, 1, 1)
    assert sd["backbone.layer2.0.bn1.weight"] == (128,)  # pre-activation: BN on the block input
    assert sd["backbone.layer2.0.bn2.weight"] == (256,)
    assert "backbone.fc.weight" not in sd and sd["pose_fc.weight"] == (9, 1024)
    assert infer_backbone_str(model.state_dict()) == "resnet34_width=2"


# --------------------------------------------------------------------------------------------------
# Independent functional references
# --------------------------------------------------------------------------------------------------
def _bn(x, sd, p):
    return F.batch_norm(
        x, sd[f"{p}.running_mean"], sd[f"{p}.running_var"], sd[f"{p}.weight"], sd[f"{p}.bias"],
        training=False, eps=1e-5,
    )


def _reference_vanilla(sd, x, depths, head):
    """torchvision BasicBlock ResNet written with torch.nn.functional, read from the weights."""
    y = F.conv2d(x, sd["backbone.conv1.weight"], stride=2, padding=3)
    y = F.max_pool2d(F.relu(_bn(y, sd, "backbone.bn1")), kernel_size=3, stride=2, padding=1)
    for layer, n_blocks in enumerate(depths, start=1):
        for b in range(n_blocks):
            p = f"backbone.layer{layer}.{b}"
            stride = 2 if (b == 0 and layer > 1) else 1
            out = F.relu(_bn(F.conv2d(y, sd[f"{p}.conv1.weight"], stride=stride, padding=1), sd, f"{p}.bn1"))
            out = _bn(F.conv2d(out, sd[f"{p}.conv2.weight"], padding=1), sd, f"{p}.bn2")
            if f"{p}.downsample.0.weight" in sd:
                short = _bn(F.conv2d(y, sd[f"{p}.downsample.0.weight"], stride=stride), sd, f"{p}.downsample.1")
            else:
                short = y
            y = F.relu(out + short)
    feat = F.linear(F.adaptive_avg_pool2d(y, 1).flatten(1), sd["backbone.fc.weight"], sd["backbone.fc.bias"])
    return F.linear(feat, sd[f"{head}.weight"], sd[f"{head}.bias"])


def _reference_wide(sd, x, depths, head):
    """Official WideResNet (pre-activation BasicBlockV2), functional, read from the weights."""
    y = F.conv2d(x, sd["backbone.conv1.weight"], stride=2, padding=2)
    y = F.max_pool2d(F.relu(_bn(y, sd, "backbone.bn1")), kernel_size=3, stride=2, padding=1)
    for layer, n_blocks in enumerate(depths, start=1):
        for b in range(n_blocks):
            p = f"backbone.layer{layer}.{b}"
            stride = 2 if (b == 0 and layer > 1) else 1
            a = F.relu(_bn(y, sd, f"{p}.bn1"))
            short = F.conv2d(a, sd[f"{p}.downsample.weight"], stride=stride) if f"{p}.downsample.weight" in sd else y
            out = F.relu(_bn(F.conv2d(a, sd[f"{p}.conv1.weight"], stride=stride, padding=1), sd, f"{p}.bn2"))
            y = F.conv2d(out, sd[f"{p}.conv2.weight"], padding=1) + short
    feat = y.flatten(2).mean(-1)
    return F.linear(feat, sd[f"{head}.weight"], sd[f"{head}.bias"])


@pytest.mark.parametrize(
    "kind,channels,backbone,depths",
    [
        ("coarse", 9, "vanilla_resnet34", (3, 4, 6, 3)),
        ("refiner", 27, "vanilla_resnet18", (2, 2, 2, 2)),
    ],
)
def test_vanilla_resnet_matches_functional_reference(kind, channels, backbone, depths):
    model = _randomize_bn(random_pose_model(kind, channels, backbone, seed=3))
    x = torch.rand(2, channels, H, W, generator=torch.Generator().manual_seed(0))
    head = "views_logits_head" if kind == "coarse" else "pose_fc"
    with torch.no_grad():
        ref = _reference_vanilla(model.state_dict(), x, depths, head)
        torch.testing.assert_close(model(x), ref, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("backbone,depths", [("resnet18", (2, 2, 2, 2)), ("resnet34", (3, 4, 6, 3))])
def test_wide_resnet_matches_functional_reference(backbone, depths):
    model = _randomize_bn(random_pose_model("refiner", 27, backbone, seed=4))
    with torch.no_grad():  # default-initialised heads: larger outputs make the check meaningful
        model.pose_fc.weight.normal_(0, 0.05)
    x = torch.rand(2, 27, H // 2, W // 2, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        ref = _reference_wide(model.state_dict(), x, depths, "pose_fc")
        out = model(x)
    assert out.abs().max() > 1e-2
    torch.testing.assert_close(out, ref, rtol=1e-4, atol=1e-4)


# --------------------------------------------------------------------------------------------------
# Run folders: config.yaml + checkpoint.pth.tar
# --------------------------------------------------------------------------------------------------
def test_save_and_load_round_trip(tmp_path):
    model = _randomize_bn(random_pose_model("coarse", 9, seed=5))
    run_dir = save_run_dir(model, tmp_path / "coarse-run", epoch=42)
    ckpt = torch.load(run_dir / "checkpoint.pth.tar", weights_only=True)
    assert set(ckpt) == {"state_dict", "epoch"} and ckpt["epoch"] == 42
    assert "backbone.layer1.0.conv1.weight" in ckpt["state_dict"]
    cfg = yaml.safe_load((run_dir / "config.yaml").read_text())  # plain YAML, no tags
    assert cfg["backbone_str"] == "vanilla_resnet34" and cfg["n_rendered_views"] == 1

    loaded = load_pose_model(run_dir)
    assert not loaded.training and loaded.epoch == 42 and loaded.config.run_id == "coarse-run"
    assert loaded.kind == "coarse" and loaded.n_input_channels == 9
    assert loaded.config.render_normals and loaded.config.remove_TCO_rendering
    x = torch.rand(3, 9, H, W)
    torch.testing.assert_close(_forward(loaded, x), _forward(model, x), rtol=0, atol=1e-6)


def test_round_trip_keeps_depth_settings_and_pinned_channels(tmp_path):
    model = random_pose_model("refiner", 32, "vanilla_resnet18", seed=6)
    loaded = load_pose_model(save_run_dir(model, tmp_path / "rgbd"))
    assert loaded.config.depth_normalization_type == "tCR_scale_clamp_center"
    assert (loaded.config.input_depth, loaded.config.render_depth, loaded.n_input_channels) == (True, True, 32)
    odd = random_pose_model("coarse", 27, "vanilla_resnet18", seed=6)  # not a formula channel count
    loaded = load_pose_model(save_run_dir(odd, tmp_path / "odd"))
    assert loaded.n_input_channels == 27 and loaded.kind == "coarse"
    x = torch.rand(1, 27, H, W)
    torch.testing.assert_close(_forward(loaded, x), _forward(odd, x), rtol=0, atol=1e-6)


def test_save_run_dir_rejects_a_config_that_does_not_fit(tmp_path):
    model = random_pose_model("refiner", 27, "vanilla_resnet18")
    with pytest.raises(ValueError, match="do not fit"):
        save_run_dir(model, tmp_path / "bad", config=config_for_channels("refiner", 32, "vanilla_resnet18"))


TAGGED_REFINER_YAML = """\
!!python/object:megapose.training.training_config.TrainingConfig
backbone_str: vanilla_resnet18
n_rendered_views: 4
multiview_type: front_3views
render_normals: true
predict_pose_update: true
predict_rendered_views_logits: false
remove_TCO_rendering: false
input_depth: false
render_depth: false
depth_augmentation: false
depth_normalization_type: tCR_scale_clamp_center
input_resize: !!python/tuple [540, 720]
init_euler_deg_std: !!python/tuple [15, 15, 15]
train_datasets:
- !!python/object:megapose.training.training_config.DatasetConfig
  ds_name: gso.nomesh.train
  n_repeats: 1
hardware: !!python/object:megapose.training.training_config.HardwareConfig {n_cpus: 8, n_gpus: 1}
lr: !!python/object/apply:numpy.core.multiarray.scalar
- !!python/object/apply:numpy.dtype
  args: [f8, false, true]
  state: !!python/tuple [3, <, null, null, null, -1, -1, 0]
- !!binary |
  AAAAAAAAAAA=
loss_fn: !!python/name:torch.nn.functional.mse_loss ''
pytorch_version: !!python/str 1.11.0
"""


def test_load_tagged_yaml_config(tmp_path):
    model = random_pose_model("refiner", 27, "vanilla_resnet18", seed=7)
    run_dir = _write_run(tmp_path / "refiner-rgb-1", TAGGED_REFINER_YAML, model.state_dict())
    loaded = load_pose_model(run_dir)
    cfg = loaded.config
    assert cfg.multiview_type == "TCO+front_3views"  # legacy name renamed
    assert (cfg.kind, cfg.n_rendered_views, cfg.n_input_channels) == ("refiner", 4, 27)
    assert cfg.depth_normalization_type == "tCR_scale_clamp_center"  # kept: depth_augmentation present
    assert cfg.raw["input_resize"] == [540, 720] and cfg.raw["hardware"] == {"n_cpus": 8, "n_gpus": 1}
    assert cfg.raw["loss_fn"] == "torch.nn.functional.mse_loss"
    assert loaded.epoch == 12
    x = torch.rand(2, 27, H, W)
    torch.testing.assert_close(_forward(loaded, x), _forward(model, x), rtol=0, atol=1e-6)


def test_safe_yaml_never_constructs_objects(tmp_path):
    marker = tmp_path / "yaml_marker"
    text = f"""\
    !!python/object/new:argparse.Namespace
    state:
      backbone_str: resnet18
      cmd: !!python/object/apply:os.system ["touch {marker}"]
      sub: !!python/object/apply:subprocess.check_output [[touch, {marker}]]
      obj: &a !!python/object:collections.OrderedDict {{self: *a, x: 1}}
      cfg: !!python/object/new:omegaconf.dictconfig.DictConfig
        state:
          _metadata: !!python/object:omegaconf.base.ContainerMetadata {{ref_type: null}}
          _parent: null
          _content:
            n_rendered_views: !!python/object:omegaconf.nodes.AnyNode
              _val: 4
              _metadata: null
              _parent: null
    """
    data = parse_config_yaml(textwrap.dedent(text))
    assert not marker.exists()
    assert data["backbone_str"] == "resnet18"
    assert data["cmd"] == [f"touch {marker}"]
    assert data["obj"]["x"] == 1
    assert data["cfg"] == {"n_rendered_views": 4}  # pickled OmegaConf collapsed to plain data
    assert issubclass(PlainYamlLoader, yaml.SafeLoader)
    with pytest.raises(yaml.constructor.ConstructorError):  # the plain SafeLoader refuses the tags
        yaml.safe_load(textwrap.dedent(text))


def test_yaml_aliases_stay_shared():
    """An alias bomb stays a small shared structure (no exponential copy on parse or save)."""
    bomb = "a: &a [x, x, x, x, x, x, x, x, x]\n" + "".join(
        f"{chr(98 + i)}: &{chr(98 + i)} [" + ", ".join([f"*{chr(97 + i)}"] * 9) + "]\n" for i in range(8)
    )
    data = parse_config_yaml(bomb)
    assert data["i"][0] is data["i"][8] and data["b"][0] is data["a"]
    assert check_update_config(data)["i"] is data["i"]


def test_old_and_new_key_names(tmp_path):
    coarse = random_pose_model("coarse", 9, "vanilla_resnet18", seed=8)
    old_keys = {}
    for k, v in coarse.state_dict().items():
        if k.startswith("backbone."):
            old_keys["backbone.backbone." + k[len("backbone."):]] = v
        else:
            old_keys[k.replace("views_logits_head.", "backbone.head.0.")] = v
    assert "backbone.head.0.weight" in old_keys and "backbone.backbone.conv1.weight" in old_keys
    config_text = """\
    backbone_str: vanilla_resnet18
    n_rendered_views: 1
    multiview_type: 1view_TCO
    remove_TCO_rendering: true
    predict_rendered_views_logits: true
    predict_pose_update: false
    render_normals: true
    """
    x = torch.rand(2, 9, H, W)
    expected = _forward(coarse, x)
    for name, sd in (("old", old_keys), ("new", coarse.state_dict())):
        loaded = load_pose_model(_write_run(tmp_path / name, config_text, sd))
        torch.testing.assert_close(_forward(loaded, x), expected, rtol=0, atol=1e-6)
        assert set(loaded.state_dict()) == set(coarse.state_dict())


@pytest.mark.parametrize("render_normals,channels", [(True, 9), (None, 6)])
def test_legacy_input_strategy_config(tmp_path, render_normals, channels):
    """Old coarse configs: input_strategy=input=obs+one_render, no view / head keys."""
    config_text = "input_strategy: input=obs+one_render\nbackbone_str: vanilla_resnet18\nmultiview_type: front_3views\n"
    if render_normals is not None:
        config_text += "render_normals: true\n"
    coarse = random_pose_model("coarse", channels, "vanilla_resnet18", seed=9)
    loaded = load_pose_model(_write_run(tmp_path / f"legacy{channels}", config_text, coarse.state_dict()))
    cfg = loaded.config
    assert cfg.is_coarse_compat and cfg.kind == "coarse"
    assert (cfg.n_rendered_views, cfg.multiview_type, cfg.remove_TCO_rendering) == (1, "1view_TCO", True)
    assert cfg.n_input_channels == channels and cfg.depth_normalization_type == "tCR_scale"
    assert _forward(loaded, torch.rand(1, channels, H, W)).shape == (1, 1)


def test_check_update_config_defaults():
    cfg = check_update_config({"n_views": 3, "multiview_type": "front_5views"})
    assert cfg["n_rendered_views"] == 3 and "n_views" not in cfg
    assert cfg["multiview_type"] == "TCO+front_5views"
    assert (cfg["predict_pose_update"], cfg["remove_TCO_rendering"], cfg["predict_rendered_views_logits"]) == (True, False, False)
    assert (cfg["render_normals"], cfg["render_depth"], cfg["input_depth"]) == (False, False, False)
    assert cfg["depth_normalization_type"] == "tCR_scale" and cfg["renderer"] == "panda3d"
    cfg = check_update_config({"depth_normalization_type": "tCR_scale_clamp_center"})
    assert cfg["depth_normalization_type"] == "tCR_scale" and cfg["multiview_type"] == "TCO"
    cfg = check_update_config({"depth_augmentation": True, "depth_normalization_type": "tCR_scale_clamp_center"})
    assert cfg["depth_normalization_type"] == "tCR_scale_clamp_center"
    assert check_update_config({"multiview_type": "front_1view"})["multiview_type"] == "TCO+front_1view"
    assert check_update_config({})["n_rendered_views"] == 1


def test_backbone_inferred_when_config_lacks_it(tmp_path):
    model = random_pose_model("refiner", 27, "resnet18", seed=10)
    config_text = "n_rendered_views: 4\nrender_normals: true\nmultiview_type: TCO+front_3views\n"
    loaded = load_pose_model(_write_run(tmp_path / "nobackbone", config_text, model.state_dict()))
    assert loaded.backbone_str == "resnet18"


def test_strict_load_errors_are_clear(tmp_path):
    refiner = random_pose_model("refiner", 27, "vanilla_resnet18", seed=11)
    base = "backbone_str: vanilla_resnet18\nrender_normals: true\nmultiview_type: TCO\n"
    # Config says 1 view (9 channels), checkpoint has 27 input channels.
    run = _write_run(tmp_path / "shape", base + "n_rendered_views: 1\n", refiner.state_dict())
    with pytest.raises(CheckpointMismatchError, match=r"wrong shapes \(1\).*backbone\.conv1\.weight: checkpoint \(64, 27, 7, 7\) vs network \(64, 9, 7, 7\)"):
        load_pose_model(run)
    sd = dict(refiner.state_dict())
    sd.pop("pose_fc.bias")
    sd["extra.weight"] = torch.zeros(1)
    run = _write_run(tmp_path / "keys", base + "n_rendered_views: 4\n", sd)
    with pytest.raises(CheckpointMismatchError) as err:
        load_pose_model(run)
    assert "missing keys (1): pose_fc.bias" in str(err.value) and "unexpected keys (1): extra.weight" in str(err.value)
    wide = random_pose_model("refiner", 27, "resnet18", seed=11)
    run = _write_run(tmp_path / "backbone", base + "n_rendered_views: 4\n", wide.state_dict())
    with pytest.raises(CheckpointMismatchError, match="looks like backbone_str='resnet18'"):
        load_pose_model(run)
    with pytest.raises(FileNotFoundError, match="checkpoint.pth.tar"):
        (tmp_path / "nockpt").mkdir()
        (tmp_path / "nockpt" / "config.yaml").write_text(base)
        load_pose_model(tmp_path / "nockpt")


class _Payload:
    """Unpickling this runs ``touch <marker>`` (a real os.system reduce)."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_malicious_checkpoint_is_refused_and_never_runs(tmp_path):
    # The payload is real: a plain unpickle does create its marker.
    proof = tmp_path / "proof_marker"
    pickle.loads(pickle.dumps(_Payload(proof)))
    assert proof.exists()

    config_text = "backbone_str: vanilla_resnet18\nrender_normals: true\nn_rendered_views: 4\n"
    state = random_pose_model("refiner", 27, "vanilla_resnet18").state_dict()
    marker = tmp_path / "marker"
    run = tmp_path / "evil-zip"
    run.mkdir()
    (run / "config.yaml").write_text(config_text)
    torch.save({"state_dict": state, "epoch": _Payload(marker)}, run / "checkpoint.pth.tar")
    with pytest.raises(UnsafeCheckpointError, match="needs arbitrary code.*refused") as err:
        load_pose_model(run)
    assert isinstance(err.value, RuntimeError) and "posix.system" in str(err.value)
    assert not marker.exists()

    run = tmp_path / "evil-raw-pickle"  # legacy (non-zip) file layout
    run.mkdir()
    (run / "config.yaml").write_text(config_text)
    (run / "checkpoint.pth.tar").write_bytes(pickle.dumps({"state_dict": _Payload(marker), "epoch": 1}))
    with pytest.raises(UnsafeCheckpointError, match="refused"):
        load_pose_model(run)
    assert not marker.exists()


# --------------------------------------------------------------------------------------------------
# Named models
# --------------------------------------------------------------------------------------------------
SPEC_TABLE = {  # spec §1 table: coarse, refiner, requires_depth, depth refiner, iters, hypotheses, run_depth_refiner
    "megapose-1.0-RGB": ("coarse-rgb-906902141", "refiner-rgb-653307694", False, None, 5, 1, False),
    "megapose-1.0-RGBD": ("coarse-rgb-906902141", "refiner-rgbd-288182519", True, None, 5, 1, False),
    "megapose-1.0-RGB-multi-hypothesis": ("coarse-rgb-906902141", "refiner-rgb-653307694", False, None, 5, 5, False),
    "megapose-1.0-RGB-multi-hypothesis-icp": ("coarse-rgb-906902141", "refiner-rgb-653307694", True, "ICP", 5, 5, True),
}


def test_named_model_registry_matches_spec():
    assert set(NAMED_MODELS) == set(SPEC_TABLE)
    for name, row in SPEC_TABLE.items():
        m = get_named_model(name)
        got = (m.coarse_run_id, m.refiner_run_id, m.requires_depth, m.depth_refiner,
               m.n_refiner_iterations, m.n_pose_hypotheses, m.run_depth_refiner)
        assert got == row, name
    with pytest.raises(Exception):
        get_named_model("megapose-1.0-RGB").n_pose_hypotheses = 3  # frozen
    with pytest.raises(KeyError, match="known"):
        get_named_model("megapose-2.0")


def test_missing_models_dir_gives_clear_error(tmp_path, monkeypatch):
    missing = tmp_path / "nowhere" / "megapose-models"
    with pytest.raises(ModelsNotFoundError) as err:
        resolve_named_model("megapose-1.0-RGBD", missing)
    msg = str(err.value)
    assert isinstance(err.value, FileNotFoundError)
    for needle in (str(missing), "refiner-rgbd-288182519", "coarse-rgb-906902141", "never downloads",
                   "python -m megapose.scripts.download --megapose_models", "happypose",
                   "config.yaml", "checkpoint.pth.tar", "https://", "megapose-download --models-dir"):
        assert needle in msg, needle
    monkeypatch.delenv("MEGAPOSE_MODELS_DIR", raising=False)
    monkeypatch.delenv("MEGAPOSE_DATA_DIR", raising=False)
    with pytest.raises(ModelsNotFoundError, match="no models_dir"):
        load_named_model("megapose-1.0-RGB")


def test_load_named_model_from_models_dir(tmp_path):
    coarse = random_pose_model("coarse", 9, "vanilla_resnet18", seed=12)
    refiner = random_pose_model("refiner", 27, "vanilla_resnet18", seed=13)
    save_run_dir(coarse, tmp_path / "coarse-rgb-906902141")
    with pytest.raises(ModelsNotFoundError, match="refiner-rgb-653307694"):
        resolve_named_model("megapose-1.0-RGB", tmp_path)
    save_run_dir(refiner, tmp_path / "refiner-rgb-653307694")
    loaded = load_named_model("megapose-1.0-RGB-multi-hypothesis", tmp_path)
    assert loaded.spec.n_pose_hypotheses == 5
    assert (loaded.coarse.kind, loaded.refiner.kind) == ("coarse", "refiner")
    assert loaded.refiner.config.run_id == "refiner-rgb-653307694"


# --------------------------------------------------------------------------------------------------
# Speed options
# --------------------------------------------------------------------------------------------------
def test_bf16_autocast_and_channels_last_close_to_fp32():
    model = _randomize_bn(random_pose_model("refiner", 27, "vanilla_resnet18", seed=14))
    with torch.no_grad():
        model.pose_fc.weight.normal_(0, 0.05)
    x = torch.rand(2, 27, H // 2, W // 2, generator=torch.Generator().manual_seed(2))
    ref = _forward(model, x)
    model.configure_inference(channels_last=True)
    torch.testing.assert_close(_forward(model, x), ref, rtol=1e-4, atol=1e-4)
    model.configure_inference(autocast_dtype=torch.bfloat16, channels_last=True)
    out = _forward(model, x)
    assert out.dtype == torch.float32
    assert (out - ref).abs().max() <= 0.05 * ref.abs().max() + 1e-3
    cast = copy.deepcopy(model).configure_inference(autocast_dtype=torch.bfloat16, channels_last=True,
                                                    cast_weights=True)   # lossy: on a copy
    assert cast.pose_fc.weight.dtype == torch.bfloat16
    out = _forward(cast, x)
    assert out.dtype == torch.float32
    assert (out - ref).abs().max() <= 0.05 * ref.abs().max() + 1e-3
    with pytest.raises(ValueError, match="cast_weights"):
        cast.configure_inference(cast_weights=True)
    model.configure_inference()
    torch.testing.assert_close(_forward(model, x), ref, rtol=0, atol=1e-6)


def test_frozen_forward_is_bit_identical_and_follows_the_configuration():
    for dtype in (None, torch.bfloat16):
        model = _randomize_bn(random_pose_model("refiner", 27, "resnet18_width=0.25", seed=15))
        model.configure_inference(autocast_dtype=dtype, channels_last=True, cast_weights=dtype is not None)
        frozen = copy.deepcopy(model).configure_inference(autocast_dtype=dtype, channels_last=True,
                                                          cast_weights=dtype is not None, freeze=True)
        gen = torch.Generator().manual_seed(3)
        for batch, (h, w) in ((1, (H // 2, W // 2)), (3, (H // 2, W // 2)), (2, (H // 4, W // 4))):
            x = torch.rand(batch, 27, h, w, generator=gen)   # traced once, then other batches and sizes
            with torch.inference_mode():
                assert torch.equal(frozen(x), model(x)), (dtype, batch, h, w)
        assert frozen._frozen_heads is not None and "_frozen_heads" not in dict(frozen.named_modules())
        assert frozen.folded()._frozen_heads is None   # a copy does not carry the trace of old weights
        with torch.enable_grad():                       # training forwards never use the trace
            frozen.train()
            x = torch.rand(2, 27, H // 4, W // 4, requires_grad=True)
            assert frozen(x).requires_grad
    with pytest.raises(ValueError, match="autocast"):
        model.configure_inference(autocast_dtype=torch.bfloat16, freeze=True)
