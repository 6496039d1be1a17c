# Copyright 2026 egoallo_ros developers
#
# Licensed under the Apache License, Version 2.0 (the "License");
# you may not use this file except in compliance with the License.
# You may obtain a copy of the License at
#
#     http://www.apache.org/licenses/LICENSE-2.0
#
# Unless required by applicable law or agreed to in writing, software
# distributed under the License is distributed on an "AS IS" BASIS,
# WITHOUT WARRANTIES OR CONDITIONS OF ANY KIND, either express or implied.
# See the License for the specific language governing permissions and
# limitations under the License.

"""Training the motion prior: AdamW, warm-up then constant or cosine LR, EMA, resumable.

CPU by default; CUDA with bf16 autocast when a GPU is present; data parallel under `torchrun`
(each process draws its own windows; gradients are averaged by DDP). Checkpoints are written in
the official layout, and the optimizer state in a safetensors file beside them (no pickles),
so a run stopped at any time resumes from its last checkpoint. The EMA of the weights is its
own experiment dir in the official layout (`OUT/ema/`), so evaluation, export and the
estimator read it like any checkpoint.
"""

from __future__ import annotations

from collections.abc import Sequence
import csv
from dataclasses import asdict, dataclass, replace
import json
import math
import os
from pathlib import Path
import signal
import time
from typing import TextIO

import numpy as np
from safetensors.torch import load_file, save_file
import torch
from tqdm import tqdm

from egoallo_ros.body.model import BodyModel
from egoallo_ros.diffusion.loss import diffusion_loss, LossConfig, TrainingBatch
from egoallo_ros.diffusion.schedule import NoiseSchedule
from egoallo_ros.geometry import quat_to_matrix
from egoallo_ros.model.checkpoint import load_denoiser, resolve_checkpoint_dir, save_checkpoint
from egoallo_ros.model.config import DenoiserConfig, NAMED_CONFIGS
from egoallo_ros.model.network import EgoDenoiser
from egoallo_ros.model.state import DenoiseState

OPTIMIZER_FILE = "optimizer.safetensors"
EMA_DIR = "ema"
#: Loss terms logged per row of trainlog.csv.
LOG_TERMS = ("betas", "body_rotmats", "contacts", "hand_rotmats", "joints")


@dataclass(frozen=True)
class TrainConfig:
    """Optimization settings (reference: lr 1e-4, wd 1e-4, warm-up 1000, batch 256, clip 1)."""

    batch_size: int = 32
    learning_rate: float = 1e-4
    weight_decay: float = 1e-4
    warmup_steps: int = 1000
    #: "constant" after warm-up (the reference), or "cosine": decays to
    #: `min_lr_ratio`·lr at `max_steps`, so a fixed budget ends on small steps.
    lr_schedule: str = "constant"
    min_lr_ratio: float = 0.05
    #: The step the schedule starts from (a run initialized from a step-N checkpoint warms up
    #: again from N: its optimizer moments are new).
    schedule_origin: int = 0
    #: Decay of the exponential moving average of the weights (0 disables it).
    ema_decay: float = 0.0
    max_grad_norm: float = 1.0
    subseq_len: int = 128
    max_steps: int = 1_000_000
    max_minutes: float = math.inf
    checkpoint_every: int = 500
    #: Newest checkpoints kept (0: all, e.g. for a learning curve); older ones only cost disk.
    keep_checkpoints: int = 3
    log_every: int = 10
    val_every: int = 500
    val_windows: int = 64
    seed: int = 0
    #: Train the hand outputs on finger-less mocap too (see LossConfig).
    hands_from_static_sequences: bool = True
    #: The paper's NoShape ablation: the β target is the mean shape (zeros), so the model never
    #: learns body shape and every estimate has the mean body's height.
    no_shape: bool = False
    #: Weight of the joint-position loss term (`LossConfig.joints`; 0: the reference's loss).
    joint_loss: float = 0.0
    #: Training windows replayed at speeds in [1 − w, 1 + w] (`TrainingSet.sample_warped_batch`;
    #: 0: as recorded). The validation windows stay as recorded, comparable across runs.
    time_warp: float = 0.0
    #: `LossConfig.noise_weighting` of the training loss (the validation loss stays the
    #: reference's, comparable across runs).
    noise_weighting: str = "reference"
    #: `LossConfig.end_frames` / `end_weight` of the training loss (0 frames: every frame alike).
    end_frames: int = 0
    end_weight: float = 1.0
    #: Dropout while training (`EgoDenoiser.set_dropout`); None: the model config's.
    dropout: float | None = None

    def __post_init__(self) -> None:
        """Reject settings the loop cannot run with, naming the field."""
        if self.lr_schedule not in ("constant", "cosine"):
            raise ValueError(f"lr_schedule must be constant or cosine, not {self.lr_schedule!r}")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"ema_decay must be in [0, 1), got {self.ema_decay}")
        if not 0.0 <= self.min_lr_ratio <= 1.0:
            raise ValueError(f"min_lr_ratio must be in [0, 1], got {self.min_lr_ratio}")
        if not (self.joint_loss >= 0.0 and math.isfinite(self.joint_loss)):
            raise ValueError(f"joint_loss must be finite and >= 0, got {self.joint_loss}")
        if not 0.0 <= self.time_warp < 1.0:
            raise ValueError(f"time_warp must be in [0, 1), got {self.time_warp}")
        if self.dropout is not None and not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout}")
        # Its checks, before any data loads.
        LossConfig(noise_weighting=self.noise_weighting, end_frames=self.end_frames,
                   end_weight=self.end_weight)


def arrays_to_batch(arrays: dict[str, np.ndarray], device: torch.device | str = "cpu",
                    no_shape: bool = False) -> TrainingBatch:
    """A TrainingBatch from stacked training-set windows (`TrainingSet.sample_batch`).

    `no_shape` replaces every β by the mean shape (zeros), for the NoShape ablation.
    """
    def get(key: str) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(arrays[key])).to(device)

    body_quats = get("body_quats").float()             # (B, T, 21, 4)
    B, T = body_quats.shape[:2]
    betas = get("betas").float().reshape(B, 1, 16)
    if no_shape:
        betas = torch.zeros_like(betas)
    state = DenoiseState(
        betas=betas.expand(B, T, 16),
        body_rotmats=quat_to_matrix(body_quats),
        contacts=get("contacts").float(),
        hand_rotmats=quat_to_matrix(get("hand_quats").float()),
    )
    return TrainingBatch(
        x_0=state.pack(),
        T_world_cpf=get("T_world_cpf").float(),
        T_cpf_tm1_cpf_t=get("T_cpf_tm1_cpf_t").float(),
        mask=get("mask").bool(),
    )


def lr_at(step: int, config: TrainConfig) -> float:
    """Linear warm-up from `schedule_origin`, then constant or cosine down to `max_steps`."""
    since = max(step - config.schedule_origin, 0)
    warm = min(1.0, (since + 1) / max(config.warmup_steps, 1))
    if config.lr_schedule == "constant":
        return config.learning_rate * warm
    span = max(config.max_steps - config.schedule_origin - config.warmup_steps, 1)
    progress = min(max((since - config.warmup_steps) / span, 0.0), 1.0)
    r = config.min_lr_ratio
    return config.learning_rate * warm * (r + (1 - r) * 0.5 * (1 + math.cos(math.pi * progress)))


class WeightAverage:
    """Exponential moving average of a model's floating-point weights (fp32, same device)."""

    def __init__(self, model: torch.nn.Module, decay: float) -> None:
        """Start the average at the model's current weights."""
        self.decay = decay
        self.shadow = {k: v.detach().clone().float() for k, v in model.state_dict().items()}

    @torch.no_grad()
    def update(self, model: torch.nn.Module) -> None:
        """shadow ← d·shadow + (1 − d)·weights."""
        for k, v in model.state_dict().items():
            if v.dtype.is_floating_point:
                self.shadow[k].lerp_(v.detach().float(), 1.0 - self.decay)

    def copy_to(self, model: EgoDenoiser) -> EgoDenoiser:
        """A copy of `model` holding the averaged weights."""
        averaged = EgoDenoiser(model.config).to(next(model.parameters()).device)
        averaged.load_state_dict(self.shadow)
        return averaged.eval()


def save_optimizer(path: Path, optimizer: torch.optim.AdamW, model: torch.nn.Module,
                   step: int) -> None:
    """AdamW moments by parameter name, plus the step, in safetensors."""
    names = {id(p): n for n, p in model.named_parameters()}
    tensors: dict[str, torch.Tensor] = {}
    for group in optimizer.param_groups:
        for p in group["params"]:
            st = optimizer.state.get(p)
            if not st:
                continue
            n = names[id(p)]
            tensors[f"exp_avg/{n}"] = st["exp_avg"].detach().cpu().contiguous()
            tensors[f"exp_avg_sq/{n}"] = st["exp_avg_sq"].detach().cpu().contiguous()
            tensors[f"step/{n}"] = torch.as_tensor(st["step"], dtype=torch.float32).reshape(1)
    tmp = path.with_suffix(".tmp")
    save_file(tensors, str(tmp), metadata={"step": str(step)})
    tmp.replace(path)


def load_optimizer(path: Path, optimizer: torch.optim.AdamW, model: torch.nn.Module) -> None:
    """Restore what `save_optimizer` wrote."""
    tensors = load_file(str(path))
    params = dict(model.named_parameters())
    for n, p in params.items():
        if f"exp_avg/{n}" not in tensors:
            continue
        optimizer.state[p] = {
            "exp_avg": tensors[f"exp_avg/{n}"].to(p.device),
            "exp_avg_sq": tensors[f"exp_avg_sq/{n}"].to(p.device),
            "step": tensors[f"step/{n}"].reshape(()),
        }


@torch.no_grad()
def validation_loss(model: EgoDenoiser, schedule: NoiseSchedule,
                    batches: Sequence[TrainingBatch], seed: int,
                    loss_config: LossConfig = LossConfig()) -> float:
    """Mean loss over fixed validation batches with fixed t and noise (comparable across runs)."""
    was_training = model.training
    model.eval()
    gen = torch.Generator(device=batches[0].x_0.device).manual_seed(seed)
    total = 0.0
    for batch in batches:
        loss, _ = diffusion_loss(model, schedule, batch, loss_config, generator=gen)
        total += loss.item()
    model.train(was_training)
    return total / len(batches)


def train(data_path: str | Path, out_dir: str | Path, model_config: DenoiserConfig | str = "small",
          config: TrainConfig = TrainConfig(), device: str = "auto", resume: bool = True,
          init: str | Path | None = None) -> Path:
    """Train (or resume) a denoiser on a prepared training set; returns the experiment dir.

    `init`: a checkpoint to start from when `out_dir` has none yet (its weights, its step and,
    if it has one beside it, its EMA); the optimizer moments start fresh.
    """
    from egoallo_ros.motion.dataset import TrainingSet

    ddp = int(os.environ.get("WORLD_SIZE", "1")) > 1
    rank = int(os.environ.get("RANK", "0"))
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if ddp:
        torch.distributed.init_process_group("nccl" if device == "cuda" else "gloo")
        if device == "cuda":
            local = int(os.environ.get("LOCAL_RANK", "0"))
            torch.cuda.set_device(local)
            device = f"cuda:{local}"
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if isinstance(model_config, str):
        model_config = NAMED_CONFIGS[model_config]

    torch.manual_seed(config.seed + rank)
    model = EgoDenoiser(model_config).to(device)
    optimizer = torch.optim.AdamW(model.parameters(), lr=config.learning_rate,
                                  weight_decay=config.weight_decay)
    step = 0
    ema_source: Path | None = None
    resuming = resume and any(out_dir.glob("checkpoints_*"))
    if resuming or init is not None:
        ckpt = resolve_checkpoint_dir(out_dir if resuming or init is None else Path(init))
        loaded = load_denoiser(ckpt, device)
        if loaded.config != model_config:
            raise ValueError(f"{ckpt} holds a different model config than --config; "
                             "use a new --out or the matching --config")
        model.load_state_dict(loaded.state_dict())
        if resuming and (ckpt / OPTIMIZER_FILE).is_file():
            load_optimizer(ckpt / OPTIMIZER_FILE, optimizer, model)
        step = int(ckpt.name.split("_")[-1])
        ema_ckpt = ckpt.parent / EMA_DIR / ckpt.name
        ema_source = ema_ckpt if (ema_ckpt / "model.safetensors").is_file() else None
    if config.dropout is not None:
        model.set_dropout(config.dropout)
    ema: WeightAverage | None = None
    if config.ema_decay > 0 and rank == 0:
        ema = WeightAverage(model, config.ema_decay)
        if ema_source is not None:
            ema.shadow = {k: v.float() for k, v in
                          load_denoiser(ema_source, device).state_dict().items()}
    net: EgoDenoiser | torch.nn.parallel.DistributedDataParallel = model
    if ddp:
        net = torch.nn.parallel.DistributedDataParallel(model)

    # In memory: one fancy-indexed gather per batch instead of HDF5 reads per window.
    train_set = TrainingSet(data_path, split="train", in_memory=True)
    val_set = TrainingSet(data_path, split="val", in_memory=True)
    rng = np.random.default_rng(config.seed * 1000 + rank + step)
    val_rng = np.random.default_rng(12345)
    val_size = min(config.batch_size, config.val_windows)
    val_batches = [
        arrays_to_batch(val_set.sample_batch(val_rng, val_size, config.subseq_len), device,
                        config.no_shape)
        for _ in range(max(1, config.val_windows // val_size))
    ]
    schedule = NoiseSchedule.cosine(model_config.max_t)
    # The validation loss stays the reference's terms, comparable across runs and recipes.
    loss_config = LossConfig(hands_from_static_sequences=config.hands_from_static_sequences)
    train_loss_config = replace(loss_config, joints=config.joint_loss,
                                noise_weighting=config.noise_weighting,
                                end_frames=config.end_frames, end_weight=config.end_weight)
    body_model = BodyModel.load(device=device) if config.joint_loss > 0 else None
    use_bf16 = str(device).startswith("cuda")
    # Only rank 0 touches the log (another rank creating it first would leave it headerless).
    log_file = _open_log(out_dir, config) if rank == 0 else None
    start = time.time()
    bar = tqdm(total=config.max_steps, initial=step, disable=rank != 0, desc="train")
    model.train()
    # SIGTERM/SIGINT finish the current step and checkpoint (a background job ignores SIGINT,
    # so SIGTERM is the way to stop a nohup run).
    stop = {"requested": False}

    def request_stop(signum: int, _frame: object) -> None:
        stop["requested"] = True

    previous = {sig: signal.signal(sig, request_stop) for sig in (signal.SIGTERM, signal.SIGINT)}
    stopped_together = False
    try:
        while not _any_rank(step >= config.max_steps or stop["requested"]
                            or (time.time() - start) / 60 >= config.max_minutes, ddp, device):
            windows = (train_set.sample_warped_batch(rng, config.batch_size, config.subseq_len,
                                                     config.time_warp) if config.time_warp > 0
                       else train_set.sample_batch(rng, config.batch_size, config.subseq_len))
            batch = arrays_to_batch(windows, device, config.no_shape)
            for group in optimizer.param_groups:
                group["lr"] = lr_at(step, config)
            with torch.autocast("cuda", dtype=torch.bfloat16, enabled=use_bf16):
                loss, terms = diffusion_loss(net, schedule, batch, train_loss_config,
                                             body_model=body_model)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), config.max_grad_norm)
            optimizer.step()
            if ema is not None:
                ema.update(model)
            step += 1
            bar.update(1)
            val = ""
            if rank == 0 and step % config.val_every == 0:
                val_loss = validation_loss(model, schedule, val_batches, config.seed, loss_config)
                val = f"{val_loss:.6f}"
            if log_file is not None and (step % config.log_every == 0 or val):
                logged = {k: v.item() for k, v in terms.items()}
                csv.writer(log_file).writerow([step, f"{loss.item():.6f}"]
                                              + [f"{logged.get(k, float('nan')):.6f}"
                                                 for k in LOG_TERMS]
                                              + [f"{lr_at(step, config):.3g}", val,
                                                 f"{time.time() - start:.1f}"])
                log_file.flush()
                bar.set_postfix(loss=f"{loss.item():.4f}")
            if rank == 0 and step % config.checkpoint_every == 0:
                _checkpoint(out_dir, step, model, optimizer, ema, config.keep_checkpoints)
        stopped_together = True  # every rank agreed to stop at this step
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        if rank == 0:
            _checkpoint(out_dir, step, model, optimizer, ema, config.keep_checkpoints)
        if log_file is not None:
            log_file.close()
        bar.close()
        if ddp:
            if stopped_together:
                # No rank tears gloo down while rank 0 still writes the final checkpoint (a
                # suspected cause of a one-off SIGABRT of rank 1); after an error the other
                # ranks are not at this barrier, so it is skipped.
                torch.distributed.barrier()
            torch.distributed.destroy_process_group()
    return out_dir


def _open_log(out_dir: Path, config: TrainConfig) -> TextIO:
    """The run's CSV log, for appending (header if new); also records this start's config."""
    path = out_dir / "trainlog.csv"
    new = not path.exists()
    log_file = open(path, "a", newline="")
    if new:
        csv.writer(log_file).writerow(["step", "loss", *LOG_TERMS, "lr", "val_loss",
                                       "elapsed_s"])
    # The flags of the latest (re)start: a resumed run may extend --steps or --minutes.
    (out_dir / "train_config.json").write_text(json.dumps(asdict(config), indent=2,
                                                          default=str))
    return log_file


def _any_rank(flag: bool, ddp: bool, device: str) -> bool:
    """Whether any process raised `flag` (all ranks stop at the same step).

    A clock or a signal reaches one process first; the others would hang in DDP's all-reduce.
    """
    if not ddp:
        return flag
    t = torch.tensor([1.0 if flag else 0.0], device=device)
    torch.distributed.all_reduce(t, op=torch.distributed.ReduceOp.MAX)
    return bool(t.item() > 0)


def _checkpoint(out_dir: Path, step: int, model: EgoDenoiser, optimizer: torch.optim.AdamW,
                ema: WeightAverage | None, keep: int) -> None:
    ckpt = save_checkpoint(out_dir, step, model)
    save_optimizer(ckpt / OPTIMIZER_FILE, optimizer, model, step)
    dirs = [out_dir]
    if ema is not None:
        save_checkpoint(out_dir / EMA_DIR, step, ema.copy_to(model))
        dirs.append(out_dir / EMA_DIR)
    if keep <= 0:
        return
    for d in dirs:
        older = sorted((int(p.name.split("_")[-1]), p) for p in d.glob("checkpoints_*"))
        for _, p in older[:-keep]:
            for f in p.iterdir():
                f.unlink()
            p.rmdir()
