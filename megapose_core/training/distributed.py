"""The training engine shared by the refiner and coarse recipes: process group, DDP, mixed precision,
the time-bounded resumable loop, checkpoints in the official run-folder format.

Multi-process: the same command runs alone or under ``torchrun`` (env ``RANK`` / ``WORLD_SIZE`` /
``LOCAL_RANK`` / ``MASTER_ADDR`` / ``MASTER_PORT``); torch's own ``DistributedDataParallel`` averages
the gradients, NCCL on GPUs and gloo on CPU. Each rank draws its own random samples (official: every
GPU iterates its own random stream, seed = rank) and the global batch is ``world_size × batch_size``.
On CPU each rank gets ``cpu_count // local_world_size`` torch threads.

Precision ("auto"): bf16 autocast on CPUs with native bf16, float32 on others; on CUDA fp16 autocast with a GradScaler (official
``torch.cuda.amp``) or bf16. Losses are computed in float32.

Run folder (rank 0 writes; M ``training/utils.py:write_logs``): ``config.yaml`` and
``checkpoint.pth.tar`` = ``{"state_dict", "epoch"}`` via :func:`megapose_core.models.save_run_dir`
(so :func:`~megapose_core.models.load_pose_model` loads it like an official run), ``log.txt`` /
``log.csv`` / ``loss_curves.png`` (:mod:`.logging_utils`), and ``training_state.pth.tar`` (float32
weights, optimizer, scaler, counters) to resume. Written every ``save_every_minutes``, at each epoch
end and at the end; an interrupted run resumes from its last save when started again with the same
run folder (``--max-minutes`` counts the time of all sessions together).

Schedule (official ``make_lr_ratio_function``: linear warm-up over 50 of 700 epochs, then ÷10 at epoch
500; Adam lr 3e-4, no weight decay, grad-norm clip 1000), expressed as fractions of the planned run
(steps, or minutes for a time-bounded run): warm-up fraction 50/700, decay at 500/700.
"""
from __future__ import annotations

import contextlib
import copy
import dataclasses
import math
import os
import time
from pathlib import Path
from typing import Any, Callable, Dict, Iterator, Mapping, Optional

import numpy as np
import torch
import torch.distributed as dist

from ..models import PoseModelConfig, config_from_dict, save_run_dir
from .logging_utils import RunLogger

STATE_NAME = "training_state.pth.tar"
OFFICIAL_WARMUP_FRACTION = 50 / 700
OFFICIAL_DECAY_FRACTION = 500 / 700


# ------------------------------------------------------------------------------------ processes
@dataclasses.dataclass(frozen=True)
class DistContext:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    local_world_size: int = 1
    device: torch.device = torch.device("cpu")
    backend: Optional[str] = None

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def init_distributed(device: str = "auto", threads: Optional[int] = None) -> DistContext:
    """Join the process group described by the torchrun environment (or run alone).

    Args:
        device: "auto" (CUDA when available), "cpu" or "cuda".
        threads: torch threads of this process on CPU (default: cpu_count // local_world_size).
    """
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", str(rank)))
    local_world = int(os.environ.get("LOCAL_WORLD_SIZE", str(world)))
    use_cuda = torch.cuda.is_available() if device == "auto" else device == "cuda"
    if use_cuda:
        torch.cuda.set_device(local_rank % torch.cuda.device_count())
        dev = torch.device("cuda", torch.cuda.current_device())
    else:
        dev = torch.device("cpu")
        n = threads or max(1, (os.cpu_count() or 1) // max(local_world, 1))
        torch.set_num_threads(n)
    backend = None
    if world > 1:
        backend = "nccl" if use_cuda else "gloo"
        if not dist.is_initialized():
            dist.init_process_group(backend=backend, init_method="env://", world_size=world, rank=rank)
    return DistContext(rank, world, local_rank, local_world, dev, backend)


def cleanup_distributed() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def wrap_ddp(model: torch.nn.Module, ctx: DistContext) -> torch.nn.Module:
    """``DistributedDataParallel(model)`` in a process group, else the model itself."""
    if not ctx.distributed:
        return model
    if ctx.device.type == "cuda":
        return torch.nn.parallel.DistributedDataParallel(model, device_ids=[ctx.device.index],
                                                         output_device=ctx.device.index)
    return torch.nn.parallel.DistributedDataParallel(model)


def unwrap(model: torch.nn.Module) -> torch.nn.Module:
    return model.module if isinstance(model, torch.nn.parallel.DistributedDataParallel) else model


def all_reduce_mean(values: Mapping[str, float], ctx: DistContext,
                    counts: Optional[Mapping[str, float]] = None) -> Dict[str, float]:
    """Mean over ranks of per-rank means ``values`` (weighted by ``counts``, default 1 each).

    Ranks may hold different keys (a metric a rank did not see this period): the union is reduced.
    """
    counts = {k: 1.0 for k in values} if counts is None else counts
    if not ctx.distributed:
        return dict(values)
    gathered: list = [None] * ctx.world_size
    dist.all_gather_object(gathered, sorted(values))
    keys = sorted(set().union(*gathered))
    flat = []
    for k in keys:
        c = float(counts.get(k, 0.0)) if k in values else 0.0
        flat += [float(values[k]) * c if k in values else 0.0, c]
    t = torch.tensor(flat, dtype=torch.float64, device=ctx.device if ctx.backend == "nccl" else "cpu")
    dist.all_reduce(t)
    t = t.view(-1, 2).tolist()
    return {k: (s / c if c > 0 else float("nan")) for k, (s, c) in zip(keys, t)}


def broadcast_floats(values: list, ctx: DistContext) -> list:
    """Rank 0's list of floats, on every rank."""
    if not ctx.distributed:
        return list(values)
    t = torch.tensor(values, dtype=torch.float64, device=ctx.device if ctx.backend == "nccl" else "cpu")
    dist.broadcast(t, src=0)
    return t.tolist()


_RENDERER = None


def process_renderer(mesh_db):
    """The one renderer of this process (created on first use; later databases' meshes are added)."""
    global _RENDERER
    from ..rendering import Renderer

    if _RENDERER is None:
        _RENDERER = Renderer(mesh_db)
    else:
        _RENDERER.add_meshes(mesh_db)
    return _RENDERER


# ------------------------------------------------------------------------------------ precision
class Precision:
    """Autocast and loss scaling for one device: "auto" = fp16 + GradScaler on CUDA; on CPU bf16 where the
    CPU runs it natively (AVX512-BF16 / AMX), else float32 (emulated bf16 is ~6x slower than fp32)."""

    def __init__(self, amp: str, device: torch.device):
        if amp not in ("auto", "bf16", "fp16", "off"):
            raise ValueError(f"amp must be auto, bf16, fp16 or off, got {amp!r}")
        if amp == "auto":
            from ..runtime import cpu_has_fast_bf16
            amp = "fp16" if device.type == "cuda" else ("bf16" if cpu_has_fast_bf16() else "off")
        if amp == "fp16" and device.type != "cuda":
            raise ValueError("fp16 autocast is for CUDA; use bf16 on CPU")
        self.mode = amp
        self.device_type = device.type
        self.dtype = {"bf16": torch.bfloat16, "fp16": torch.float16}.get(amp)
        self.scaler = torch.amp.GradScaler("cuda") if amp == "fp16" else None

    def autocast(self):
        if self.dtype is None:
            return contextlib.nullcontext()
        return torch.autocast(device_type=self.device_type, dtype=self.dtype)

    def scale(self, loss: torch.Tensor) -> torch.Tensor:
        return self.scaler.scale(loss) if self.scaler is not None else loss


class StepContext:
    """What a recipe's step function gets: the (DDP) model, autocast, backward with accumulation, an RNG."""

    def __init__(self, model: torch.nn.Module, precision: Precision, rng: np.random.Generator, progress: float,
                 device: torch.device, channels_last: bool = False):
        self.model, self.precision, self.rng, self.progress, self.device = model, precision, rng, progress, device
        self.channels_last = channels_last

    def to_input(self, x: torch.Tensor) -> torch.Tensor:
        """A network input on the model's device (and memory format)."""
        x = x.to(self.device, non_blocking=True)
        return x.contiguous(memory_format=torch.channels_last) if self.channels_last else x

    def autocast(self):
        return self.precision.autocast()

    def backward(self, loss: torch.Tensor, last: bool = True) -> None:
        """Accumulate gradients of ``loss``; DDP all-reduces only on the ``last`` backward of a step."""
        sync = last or not isinstance(self.model, torch.nn.parallel.DistributedDataParallel)
        with (contextlib.nullcontext() if sync else self.model.no_sync()):
            self.precision.scale(loss).backward()


# ------------------------------------------------------------------------------------- schedule
@dataclasses.dataclass
class LoopOptions:
    """Loop and optimiser options (official defaults where they exist)."""

    run_dir: str
    batch_size: int = 16
    lr: float = 3e-4
    weight_decay: float = 0.0
    clip_grad_norm: float = 1000.0
    max_minutes: Optional[float] = None
    max_steps: Optional[int] = None
    session_minutes: Optional[float] = None   # stop this process after this long (the run resumes later)
    epoch_size: int = 1024
    warmup_fraction: float = OFFICIAL_WARMUP_FRACTION
    decay_fraction: float = OFFICIAL_DECAY_FRACTION
    decay_factor: float = 0.1
    save_every_minutes: float = 5.0
    log_every: int = 10
    amp: str = "auto"
    seed: int = 0
    checkpoint_dtype: str = "float16"
    device: str = "auto"
    threads: Optional[int] = None
    channels_last: bool = True
    tensorboard: bool = True

    def __post_init__(self):
        if self.max_minutes is None and self.max_steps is None:
            raise ValueError("give --max-minutes and/or --max-steps: the run needs a length")
        if self.checkpoint_dtype not in ("float16", "float32"):
            raise ValueError(f"checkpoint dtype must be float16 or float32, got {self.checkpoint_dtype!r}")


def lr_ratio(progress: float, opts: LoopOptions) -> float:
    """Official shape: linear warm-up (never 0: at least 1 % of the rate), then ×decay_factor from
    ``decay_fraction`` of the run on."""
    ratio = 1.0 if opts.warmup_fraction <= 0 else min(max(progress / opts.warmup_fraction, 0.01), 1.0)
    if progress >= opts.decay_fraction:
        ratio *= opts.decay_factor
    return ratio


# ------------------------------------------------------------------------------------ the loop
@dataclasses.dataclass
class TrainingResult:
    run_dir: Path
    steps: int
    samples: int
    epochs: int
    elapsed_s: float
    resumed: bool
    last_losses: Dict[str, float]


def save_checkpoint(model: torch.nn.Module, run_dir: Path, config: PoseModelConfig, epoch: int, dtype: str) -> None:
    """config.yaml + checkpoint.pth.tar (official format), weights cast to ``dtype`` (float16 halves the file)."""
    net = unwrap(model)
    folded = getattr(net, "pose_output_scale", None) is not None
    if folded:
        net = net.folded()   # a copy in the official head form: loaders need not know the training scale
    if dtype == "float16":
        net = (net if folded else copy.deepcopy(net)).half()
    save_run_dir(net, run_dir, config, epoch=epoch)


def train_loop(model: torch.nn.Module, config_dict: Mapping[str, Any], opts: LoopOptions, ctx: DistContext,
               batches: Callable[[int], Iterator[Any]], step_fn: Callable[[StepContext, Any], Dict[str, float]],
               log_prefix: str = "") -> TrainingResult:
    """Run one recipe: ``step_fn(step_ctx, batch) -> {name: float}`` does forward + backward.

    Args:
        model: the network (on ``ctx.device``); wrapped in DDP here.
        config_dict: the run's config.yaml content (official keys + this package's).
        batches: ``batches(restart) -> iterator`` of this rank's batches (restart = resume count).
        step_fn: one optimisation step's forward/backward (uses ``StepContext.backward``).

    Returns:
        :class:`TrainingResult`. Resumes from ``run_dir/training_state.pth.tar`` when present.
    """
    run_dir = Path(opts.run_dir)
    config = config_from_dict(dict(config_dict))
    state_path = run_dir / STATE_NAME
    start = {"step": 0, "samples": 0, "elapsed_s": 0.0, "epoch": 0, "restart": 0}
    resumed = False
    if opts.channels_last and ctx.device.type == "cpu":
        model = model.to(memory_format=torch.channels_last)
    optimizer = torch.optim.Adam(model.parameters(), lr=opts.lr, weight_decay=opts.weight_decay)
    precision = Precision(opts.amp, ctx.device)
    if not state_path.is_file() and (run_dir / "checkpoint.pth.tar").is_file():
        raise ValueError(f"{run_dir} holds a checkpoint but no {STATE_NAME} (not a run of this trainer, or "
                         "written elsewhere): refusing to overwrite it; use another --run-dir")
    if state_path.is_file():
        state = torch.load(state_path, map_location="cpu", weights_only=True)
        if state.get("backbone_str") != config.backbone_str or state.get("kind") != config.kind:
            raise ValueError(f"{run_dir} holds a {state.get('kind')} run with backbone {state.get('backbone_str')}; "
                             f"this is a {config.kind} run with {config.backbone_str}: use another --run-dir")
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        if precision.scaler is not None and state.get("scaler"):
            precision.scaler.load_state_dict(state["scaler"])
        start = {k: state[k] for k in start}
        start["restart"] += 1
        resumed = True
    model.train()
    ddp_model = wrap_ddp(model, ctx)
    global_batch = opts.batch_size * ctx.world_size
    steps_per_epoch = max(1, opts.epoch_size // global_batch)
    max_s = opts.max_minutes * 60 if opts.max_minutes is not None else None
    logger = RunLogger(run_dir, resume_step=start["step"], tensorboard=opts.tensorboard) if ctx.is_main else None
    rng = np.random.default_rng([opts.seed, ctx.rank, start["restart"], 7])
    data = batches(start["restart"])

    step, samples, epoch = start["step"], start["samples"], start["epoch"]
    elapsed0 = start["elapsed_s"]
    t0 = time.time()
    session_s = opts.session_minutes * 60 if opts.session_minutes is not None else None
    last_save = time.time()
    sums: Dict[str, float] = {}
    counts: Dict[str, float] = {}
    epoch_sums: Dict[str, float] = {}
    epoch_counts: Dict[str, float] = {}
    last_losses: Dict[str, float] = {}
    rate_t, rate_n = time.time(), 0

    def progress_of(elapsed: float, s: int) -> float:
        parts = []
        if max_s is not None:
            parts.append(elapsed / max_s)
        if opts.max_steps is not None:
            parts.append(s / max(opts.max_steps, 1))
        return max(parts)

    written = {"step": None}

    def log_row(lr: float, progress: float) -> None:
        nonlocal sums, counts, rate_t, rate_n, last_losses
        mean = all_reduce_mean({k: v / counts[k] for k, v in sums.items()}, ctx, counts)
        now = time.time()
        mean.update(step=step, epoch=epoch, samples=samples, lr=lr, progress=progress,
                    elapsed_s=elapsed0 + (now - t0), samples_per_s=rate_n / max(now - rate_t, 1e-9))
        last_losses = mean
        if ctx.is_main:
            logger.log_step(mean)
            print(f"{log_prefix}step {step} epoch {epoch} " + " ".join(
                f"{k}={v:.4g}" for k, v in mean.items() if k.startswith("loss") or k in ("lr", "samples_per_s")),
                flush=True)
        sums, counts = {}, {}
        rate_t, rate_n = now, 0

    def write() -> None:
        if written["step"] == step:
            return
        written["step"] = step
        if ctx.is_main:
            run_dir.mkdir(parents=True, exist_ok=True)
            state = {"model": {k: v.detach().cpu() for k, v in unwrap(ddp_model).state_dict().items()},
                     "optimizer": optimizer.state_dict(),
                     "scaler": precision.scaler.state_dict() if precision.scaler is not None else {},
                     "step": step, "samples": samples, "elapsed_s": elapsed0 + (time.time() - t0),
                     "epoch": epoch, "restart": start["restart"], "backbone_str": config.backbone_str,
                     "kind": config.kind}
            tmp = run_dir / f".{STATE_NAME}.tmp"
            torch.save(state, tmp)
            os.replace(tmp, state_path)   # the state first: a folder with a checkpoint always has one
            save_checkpoint(ddp_model, run_dir, config, epoch, opts.checkpoint_dtype)
            logger.plot()

    try:
        while True:
            elapsed = elapsed0 + (time.time() - t0)
            progress = progress_of(elapsed, step)
            since_save = time.time() - last_save
            stop_flag, save_flag, progress = broadcast_floats(
                [float(progress >= 1.0 or (session_s is not None and time.time() - t0 >= session_s)),
                 float(since_save >= opts.save_every_minutes * 60), progress], ctx)
            if save_flag:
                write()
                last_save = time.time()
            if stop_flag:
                if sums:   # the last steps since the last row
                    log_row(optimizer.param_groups[0]["lr"], progress)
                break
            lr = opts.lr * lr_ratio(progress, opts)
            for group in optimizer.param_groups:
                group["lr"] = lr
            batch = next(data)
            optimizer.zero_grad(set_to_none=True)
            sctx = StepContext(ddp_model, precision, rng, progress, ctx.device,
                               channels_last=opts.channels_last and ctx.device.type == "cpu")
            losses = step_fn(sctx, batch)
            if precision.scaler is not None:
                precision.scaler.unscale_(optimizer)
            grad_norm = float(torch.nn.utils.clip_grad_norm_(ddp_model.parameters(), max_norm=opts.clip_grad_norm))
            if precision.scaler is not None:
                precision.scaler.step(optimizer)
                precision.scaler.update()
            else:
                optimizer.step()
            step += 1
            samples += global_batch
            rate_n += global_batch
            losses = dict(losses, grad_norm=grad_norm)
            for k, v in losses.items():
                if math.isfinite(v):
                    sums[k] = sums.get(k, 0.0) + v
                    counts[k] = counts.get(k, 0.0) + 1
                    epoch_sums[k] = epoch_sums.get(k, 0.0) + v
                    epoch_counts[k] = epoch_counts.get(k, 0.0) + 1
            if step % opts.log_every == 0 or step == 1:
                log_row(lr, progress)
            if step % steps_per_epoch == 0:
                epoch += 1
                record = all_reduce_mean({f"train_{k}": v / epoch_counts[k] for k, v in epoch_sums.items()}, ctx,
                                         {f"train_{k}": c for k, c in epoch_counts.items()})
                if ctx.is_main:
                    record.update(epoch=epoch, learning_rate=lr, n_iterations=step, n_datas=samples,
                                  time=time.time(), elapsed_s=elapsed0 + (time.time() - t0))
                    logger.log_epoch(record)
                epoch_sums, epoch_counts = {}, {}
                write()
                last_save = time.time()
        write()
    finally:
        if logger is not None:
            logger.close()
    return TrainingResult(run_dir=run_dir, steps=step, samples=samples, epochs=epoch,
                          elapsed_s=elapsed0 + (time.time() - t0), resumed=resumed, last_losses=last_losses)


# ------------------------------------------------------------------------------- shared CLI parts
def add_common_arguments(p, *, batch_size: int, backbone: str, epoch_size: int) -> None:
    """Arguments every recipe has (data, run folder, backbone, loop, precision, augmentation)."""
    g = p.add_argument_group("data")
    g.add_argument("--data", nargs="+", required=True, metavar="DIR",
                   help="BOP training data: dataset folders (their train* splits) or split folders")
    g.add_argument("--min-visib-fract", type=float, default=0.1, help="smallest visible fraction of a sample")
    g.add_argument("--resize", type=int, nargs=2, metavar=("H", "W"), default=None,
                   help="bring every image to H x W (official input_resize 540 720); default: native size")
    g.add_argument("--workers", type=int, default=0,
                   help="data-loading processes per rank (0: in the loop); spawned, so a launching script "
                        "needs a __main__ guard (megapose-train has one)")
    g.add_argument("--no-object-region", action="store_true",
                   help="samples are whole images (default: the region of two GT crop boxes around the object, "
                        "at twice the render size, cut once per image and instance and cached)")
    g.add_argument("--cache-mb", type=float, default=2048,
                   help="memory for decoded object regions, per data process (0: decode every draw)")
    g.add_argument("--no-augmentation", action="store_true", help="no RGB / background / cutout augmentation")
    g.add_argument("--cutout-p", type=float, default=0.25,
                   help="probability of random occluders over the target (not official; 0 = official recipe)")
    g = p.add_argument_group("run")
    g.add_argument("--run-dir", required=True,
                   help="run folder (config.yaml, checkpoint.pth.tar, logs); resumed when it holds a training state")
    g.add_argument("--backbone", default=backbone,
                   help=f"backbone_str: vanilla_resnet34 (official), vanilla_resnet18, resnet18, resnet34, "
                        f"resnet34_width=W (default {backbone})")
    g.add_argument("--render-size", type=int, nargs=2, metavar=("H", "W"), default=[240, 320],
                   help="crop and render size of the network (official 240 320; 120 160: a quarter of the "
                        "pixels, ~4x faster; recorded in config.yaml, inference uses it)")
    g.add_argument("--batch-size", type=int, default=batch_size, help="images per rank and step")
    g.add_argument("--lr", type=float, default=3e-4, help="Adam learning rate (official 3e-4)")
    g.add_argument("--max-minutes", type=float, default=None, help="training time of the run (all sessions)")
    g.add_argument("--max-steps", type=int, default=None, help="optimisation steps of the run")
    g.add_argument("--session-minutes", type=float, default=None,
                   help="stop this process after M minutes (checkpoint written; the same command resumes)")
    g.add_argument("--epoch-size", type=int, default=epoch_size, help="samples per epoch (log.txt line + checkpoint)")
    g.add_argument("--warmup-fraction", type=float, default=OFFICIAL_WARMUP_FRACTION,
                   help="linear lr warm-up over this fraction of the run (official 50/700)")
    g.add_argument("--decay-fraction", type=float, default=OFFICIAL_DECAY_FRACTION,
                   help="lr x0.1 from this fraction of the run on (official 500/700)")
    g.add_argument("--save-every-minutes", type=float, default=5.0, help="checkpoint period")
    g.add_argument("--log-every", type=int, default=10, help="log.csv row every N steps")
    g.add_argument("--amp", choices=("auto", "bf16", "fp16", "off"), default="auto",
                   help="autocast: auto = fp16 + GradScaler on CUDA, bf16 on CPUs with native bf16, else off")
    g.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    g.add_argument("--threads", type=int, default=None, help="torch threads per rank (CPU)")
    g.add_argument("--checkpoint-dtype", choices=("float16", "float32"), default="float16",
                   help="dtype of checkpoint.pth.tar weights (float16 halves the file; loads into float32)")
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--no-tensorboard", action="store_true")


def loop_options_from_args(args) -> LoopOptions:
    return LoopOptions(run_dir=args.run_dir, batch_size=args.batch_size, lr=args.lr, max_minutes=args.max_minutes,
                       max_steps=args.max_steps, session_minutes=args.session_minutes,
                       epoch_size=args.epoch_size, warmup_fraction=args.warmup_fraction,
                       decay_fraction=args.decay_fraction, save_every_minutes=args.save_every_minutes,
                       log_every=args.log_every, amp=args.amp, seed=args.seed, checkpoint_dtype=args.checkpoint_dtype,
                       device=args.device, threads=args.threads, tensorboard=not args.no_tensorboard)


def train_and_report(train, data, recipe, opts, ctx, args) -> int:
    """Run ``train(data, recipe, opts, ctx, workers=..., data_paths=...)``, print its JSON summary line on
    rank 0 and release the process group; the shared tail of the ``megapose-train`` sub-commands."""
    import json
    try:
        t0 = time.time()
        result = train(data, recipe, opts, ctx, workers=args.workers, data_paths=args.data)
        if ctx.is_main:
            print(json.dumps({"run_dir": str(result.run_dir), "steps": result.steps, "samples": result.samples,
                              "epochs": result.epochs, "elapsed_s": round(result.elapsed_s, 1),
                              "session_s": round(time.time() - t0, 1), "resumed": result.resumed,
                              "loss": result.last_losses.get("loss")}, sort_keys=True))
    finally:
        cleanup_distributed()
    return 0
