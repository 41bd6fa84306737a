"""The trainer: one run's model, optimiser, schedule, data and validation, its loop (on one
process or under torchrun), and its checkpoints, from which a run resumes exactly (model,
optimiser, schedule, step, RNG and data position).
"""

from __future__ import annotations

import math
import os
import pathlib
import sys
import time

import torch
import torch.distributed as dist
from torch.utils.data import DataLoader

from stereonet_ros import __version__
from stereonet_ros.core.checkpoint import load_checkpoint, save_checkpoint
from stereonet_ros.core.fast import to_channels_last
from stereonet_ros.core.loss import (
    hierarchical_loss,
    level_weights,
    masked_photometric_loss,
    self_supervised_loss,
    valid_ground_truth,
    visible_in_right_view,
)
from stereonet_ros.core.model import StereoNet, StereoNetConfig, make_hint_aware, upsample_disparity
from stereonet_ros.data.datasets import MixedStereo, SyntheticStereo
from stereonet_ros.training.train.data import make_dataset, make_held_out, make_validation, with_validation_hints
from stereonet_ros.training.train.hints import ServedHints
from stereonet_ros.training.train.log import TrainingLog
from stereonet_ros.training.train.runtime import (
    ResumableDistributedSampler,
    Runtime,
    agreed_stop,
    gather_from_ranks,
    report_checksums,
)
from stereonet_ros.training.train.settings import TrainSettings
from stereonet_ros.training.train.steps import (
    TrainingError,
    autocast_context,
    autocast_dtype,
    moving_average,
    set_training_mode,
    training_views,
)
from stereonet_ros.training.train.surgery import initialise_from_other_variant, reinitialise_refinement
from stereonet_ros.training.validation import score, validate_groups

STATE_FORMAT = "stereonet_ros.train_state"


def parse_level_weights(text: str, levels: int) -> list[float] | None:
    """--level-weights "W,W,..." (coarse first) checked against the variant's levels; None when not given."""
    if not text:
        return None
    try:
        return level_weights([float(w) for w in text.split(",")], levels)
    except ValueError as error:
        raise TrainingError(f"--level-weights {text}: {error}") from error


def make_optimizer(args: TrainSettings, model: torch.nn.Module):
    """The paper's RMSProp with exponential decay, or AdamW with a one-cycle schedule; with
    --refinement-lr-scale the refinement networks are a second group at that share of the rate,
    and a hint-aware network's hint weights a third at --hint-lr-scale's."""
    scale, hint_scale = args.refinement_lr_scale, args.hint_lr_scale
    if not scale > 0 or not hint_scale > 0:
        raise TrainingError(f"--refinement-lr-scale {scale}, --hint-lr-scale {hint_scale}: must be above 0")
    parameters = model.parameters()
    hint = [p for name, p in model.named_parameters() if ".hint_input." in name]
    if scale != 1.0 or (hint and hint_scale != 1.0):
        special = {id(p) for p in [*model.refinements.parameters(), *hint]}
        parameters = [{"params": [p for p in model.parameters() if id(p) not in special], "lr": args.lr},
                      {"params": [p for p in model.refinements.parameters() if id(p) not in {id(h) for h in hint}],
                       "lr": args.lr * scale}]
        if hint:
            parameters.append({"params": hint, "lr": args.lr * hint_scale})
    if args.optimizer == "adamw":
        optimizer = torch.optim.AdamW(parameters, lr=args.lr, weight_decay=args.weight_decay)
    else:
        optimizer = torch.optim.RMSprop(parameters, lr=args.lr)
    if args.schedule == "onecycle":
        scheduler = torch.optim.lr_scheduler.OneCycleLR(optimizer, max_lr=[g["lr"] for g in optimizer.param_groups],
                                                        total_steps=args.steps + 1,
                                                        pct_start=0.05)
    else:
        scheduler = torch.optim.lr_scheduler.ExponentialLR(optimizer, gamma=0.5 ** (1.0 / args.lr_half_life))
    return optimizer, scheduler


class Trainer:
    """One training run: model, optimiser, schedule and data, resumable exactly at any checkpoint."""

    def __init__(self, args: TrainSettings, runtime: Runtime) -> None:
        self.args, self.runtime = args, runtime
        self.config = StereoNetConfig(k=args.k, refinement_levels=args.levels, max_disparity=args.max_disparity,
                                      channels=args.channels, hints=int(args.hints != "none"))
        # --hints served: each view's hints made as the node makes them (training/train/hints.py)
        self.served = (ServedHints(max_disparity=args.max_disparity, hint_free_fraction=args.hint_free_fraction,
                                   weight=args.served_weight, scale_fraction=args.served_scale_fraction)
                       if args.hints == "served" else None)
        torch.manual_seed(args.seed)  # identical initial weights on every rank
        self.model = StereoNet(self.config).to(runtime.device)
        if not args.resume:  # a resumed run's weights come from its state file
            self._initial_weights()
        self.channels_last = args.channels_last == "on" or (args.channels_last == "auto"
                                                            and runtime.device.type == "cuda")
        if self.channels_last:
            to_channels_last(self.model)
        if args.freeze_matching:
            for part in (self.model.features, self.model.cost_filter):
                part.requires_grad_(False)
        self.optimizer, self.scheduler = make_optimizer(args, self.model)
        self.level_weights = parse_level_weights(args.level_weights, self.config.refinement_levels + 1)
        self.average = None
        self.dtype = autocast_dtype(args.precision, runtime.device)
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.dtype == torch.float16)
        self.step = 0
        self.best: dict | None = None  # {"epe_px", "step", "level_epe_px"} of best.pt, the best validation so far
        self.crop_generator = torch.Generator().manual_seed(args.seed * 1000 + runtime.rank)
        if args.resume:
            self._resume(args.resume)
        if args.ema_decay and self.average is None:  # a new run, or a resumed one that starts averaging now
            self.average = moving_average(self.model, args.ema_decay)
        self.network = torch.nn.parallel.DistributedDataParallel(self.model) if runtime.distributed else self.model
        if args.compile:
            # Not core.predictor.compile_network: its inductor freezing is process-wide and for inference.
            self.network = torch.compile(self.network)
        held_out = make_held_out(args)
        self.dataset = make_dataset(args, self.config, held_out)
        self.validation = make_validation(args, self.dataset, held_out)
        if args.hints == "sgbm":  # served: validate_groups makes the node's hints itself
            self.validation = with_validation_hints(args, self.validation)
        args.out.mkdir(parents=True, exist_ok=True)
        self.log = TrainingLog(args.out, enabled=runtime.is_main, resumed_at=self.step if args.resume else None)

    def _initial_weights(self) -> None:
        args = self.args
        if args.finetune and args.init_from:
            raise TrainingError("give --finetune (same variant) or --init-from (another variant), not both")
        if args.finetune:
            checkpoint = load_checkpoint(args.finetune, expected={"k": self.config.k, "channels": self.config.channels,
                                                                  "refinement_levels": self.config.refinement_levels})
            if checkpoint.config.hints and not self.config.hints:
                raise TrainingError(f"--finetune {args.finetune} is hint-aware: train it with --hints sgbm")
            source = checkpoint.build_model(max_disparity=self.config.max_disparity)
            if self.config.hints and not checkpoint.config.hints:
                source = make_hint_aware(source)  # zero input weights: step 0 gives the unguided file's output
            self.model.load_state_dict(source.state_dict())
        if args.init_from:
            source = load_checkpoint(args.init_from)
            fresh = initialise_from_other_variant(self.model, source.config, source.state_dict)
            if self.runtime.is_main:
                print(f"stereonet_train: initialised from {args.init_from} ({source.config.variant_name}); "
                      f"fresh: {', '.join(sorted({n.rsplit('.', 1)[0] for n in fresh})) or 'nothing'}", flush=True)
        if args.reinit_refinement:
            reinitialise_refinement(self.model)

    def _resume(self, path: pathlib.Path) -> None:
        state = torch.load(path, map_location="cpu", weights_only=True)
        if state.get("format") != STATE_FORMAT:
            raise TrainingError(f"{path} is not a stereonet_train state file")
        if StereoNetConfig.from_dict(state["config"]) != self.config:
            raise TrainingError(f"--resume state has config {state['config']}, the command asks for "
                                f"{self.config.to_dict()}")
        self.model.load_state_dict(state["model"])
        if self.args.ema_decay and "average" in state:
            self.average = moving_average(self.model, self.args.ema_decay)
            self.average.load_state_dict(state["average"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self._change_schedule(state.get("args", {}))
        self.scaler.load_state_dict(state["scaler"])
        self.step = int(state["step"])
        self.best = state.get("best")  # a resumed run's best.pt is replaced only by a better validation
        torch.set_rng_state(state["torch_rng"])
        crops = state["crop_rng"]
        self.crop_generator.set_state(crops[self.runtime.rank] if self.runtime.rank < len(crops) else crops[0])

    @property
    def output_model(self) -> StereoNet:
        """What validation and model.pt see: the weights' moving average when --ema-decay is on."""
        return self.average.module if self.average is not None else self.model

    def _change_schedule(self, saved: dict) -> None:
        """A resume that gives --lr or --lr-half-life anew (a recipe trial: a lower learning rate
        from here on) scales the learning rate it has reached and decays at the new rate."""
        args = self.args
        exponential = isinstance(self.scheduler, torch.optim.lr_scheduler.ExponentialLR)
        if "lr" in saved and args.lr != saved["lr"]:
            if not exponential:
                raise TrainingError("--lr can change on --resume only with the exponential schedule")
            factor = args.lr / saved["lr"]
            for group in self.optimizer.param_groups:
                group["lr"] *= factor
                group["initial_lr"] *= factor
            self.scheduler.base_lrs = [lr * factor for lr in self.scheduler.base_lrs]
        if exponential:  # ExponentialLR is chainable: lr <- lr * gamma from wherever lr is now
            self.scheduler.gamma = 0.5 ** (1.0 / args.lr_half_life)

    def run(self) -> None:
        args, runtime = self.args, self.runtime
        sampler = ResumableDistributedSampler(self.dataset, rank=runtime.rank, world=runtime.world, seed=args.seed,
                                              shuffle=not isinstance(self.dataset, (SyntheticStereo, MixedStereo)),
                                              start=self.step * args.batch_size)
        # Samples stay a list (collate_fn=list): training_views crops and pads them, so sizes may differ.
        loader = DataLoader(self.dataset, batch_size=args.batch_size, sampler=sampler, num_workers=args.workers,
                            collate_fn=list,
                            persistent_workers=args.workers > 0, prefetch_factor=4 if args.workers > 0 else None)
        if runtime.is_main:
            group = f" (process group {dist.get_backend()})" if runtime.distributed else ""
            print(f"stereonet_train: {self.config.variant_name} ({sum(p.numel() for p in self.model.parameters())} "
                  f"params), {runtime.world} process(es) on {runtime.device}{group}, autocast {self.dtype}, "
                  f"data {args.data}, start step {self.step}, target {args.steps}", flush=True)
        started, self.last_report, losses = time.monotonic(), 0.0, []
        batches = iter(loader)
        while self.step < args.steps:
            loss = self.train_step(next(batches))
            losses.append(loss)
            elapsed = time.monotonic() - started
            # Each rank's clock is its own: the ranks agree first, then all checkpoint at this step.
            out_of_time = agreed_stop(bool(args.time_limit and elapsed > args.time_limit * 60), runtime)
            self._report(loss, losses, elapsed, out_of_time)
            if self.step % args.checkpoint_every == 0 or self.step == args.steps or out_of_time:
                self.checkpoint()
            if out_of_time:
                break
        if args.report_rank_checksums:
            report_checksums(args.out, self.model, runtime)
        self.log.close()

    def _network_inputs(self, samples: list[dict]) -> tuple[torch.Tensor, ...]:
        """training_views of the loader's samples, on the device (images NHWC with channels-last)."""
        args, device = self.args, self.runtime.device
        views = training_views(samples, crop=args.crop, both_views=not args.no_both_views,
                               factor=self.config.downsample_factor, generator=self.crop_generator,
                               hints=bool(self.config.hints), served=self.served)
        left, right, target, labelled, teacher, *extra = (t.to(device, non_blocking=True) for t in views)
        if self.channels_last:
            left, right = (t.contiguous(memory_format=torch.channels_last) for t in (left, right))
        hints = extra[0] if extra else None
        pixel_weights = extra[1] if len(extra) > 1 else None
        return left, right, target, labelled, teacher, hints, pixel_weights

    def train_step(self, samples: list[dict]) -> float:
        """One optimisation step on a loader's list of samples (both views where a sample has both);
        returns the loss."""
        args, device = self.args, self.runtime.device
        set_training_mode(self.model, frozen_batchnorm=args.batchnorm_frozen_at(self.step))
        if args.freeze_matching:  # their batch statistics stay the file's too
            self.model.features.eval()
            self.model.cost_filter.eval()
        left, right, target, labelled, teacher, hints, pixel_weights = self._network_inputs(samples)
        with autocast_context(device, self.dtype):
            output = self.network(left, right) if hints is None else self.network(left, right, hints)
        disparities = output["disparities"]
        loss = hierarchical_loss(disparities, target, max_disparity=self.config.max_disparity,
                                 scale=args.loss_scale, weights=self.level_weights, pixel_weights=pixel_weights)
        if not bool(labelled.all()):  # unlabelled pairs have no ground truth: photometric reconstruction
            loss = loss + args.self_supervised_weight * self_supervised_loss(
                disparities, left, right, samples=~labelled)
        if args.photometric_weight and bool(teacher.any()):
            loss = loss + args.photometric_weight * self._photometric_where_unlabelled(disparities, left, right,
                                                                                        target, teacher)
        self.optimizer.zero_grad(set_to_none=True)
        self.scaler.scale(loss).backward()
        self.scaler.step(self.optimizer)
        self.scaler.update()
        self.scheduler.step()
        if self.average is not None:
            self.average.update_parameters(self.model)
        self.step += 1
        return loss.item()

    def _photometric_where_unlabelled(self, disparities, left, right, target, teacher) -> torch.Tensor:
        """The photometric term on the teacher's views, over the pixels it left unlabelled and
        that the network's finest disparity shows visible in the right view (occlusions have no
        photometric answer). The robust loss keeps the labelled pixels; this term only reaches
        where the teacher is silent, so it cannot outvote it."""
        finest = upsample_disparity(disparities[-1].detach().float(), tuple(target.shape[-2:]))
        where = (~valid_ground_truth(target, self.config.max_disparity) & visible_in_right_view(finest)
                 & teacher.view(-1, 1, 1, 1))
        return masked_photometric_loss(disparities, left.float(), right.float(), where, weights=self.level_weights)

    def _report(self, loss: float, losses: list[float], elapsed: float, out_of_time: bool) -> None:
        """Validation, the CSV row and the progress line, on rank 0, when they are due."""
        args, step = self.args, self.step
        if not self.runtime.is_main:
            return
        level_epes, groups = None, None
        if step % args.validate_every == 0 or step == args.steps or out_of_time:
            groups = validate_groups(self.output_model, self.validation, device=self.runtime.device,
                                     autocast=lambda: autocast_context(self.runtime.device, self.dtype),
                                     max_disparity=self.config.max_disparity, served=self.served is not None)
            level_epes = score(groups)
            self._keep_if_best(level_epes, groups)
        lr = self.scheduler.get_last_lr()[0]
        if step % args.log_every == 0 or level_epes is not None:
            self.log.write(step, sum(losses) / len(losses), lr, level_epes[-1] if level_epes else None, elapsed,
                           level_epes, groups if groups and len(groups) > 1 else None)
            losses.clear()
        if not args.no_progress and (elapsed - self.last_report > 10 or level_epes is not None):
            self.last_report = elapsed
            rate = f" {step / elapsed:.2f} steps/s" if not args.resume else ""
            validation = (f" val EPE {level_epes[-1]:.3f} px (levels {' '.join(f'{e:.2f}' for e in level_epes)})"
                          if level_epes else "")
            if groups and len(groups) > 1:
                validation += " [" + ", ".join(f"{label} {levels[-1]:.2f}" for label, levels in groups.items()) + "]"
            print(f"step {step}/{args.steps} loss {loss:.3f} lr {lr:.2e}{validation}{rate} {elapsed / 60:.1f} min",
                  flush=True)

    def _keep_if_best(self, level_epes: list[float], groups: dict[str, list[float]]) -> None:
        """best.pt: the weights of the best validation so far (the finest level's EPE, with
        --validation-split the mean over kinds; a non-finite one never counts), written atomically
        at once, so a run that later gets worse loses nothing."""
        epe = level_epes[-1]
        if not math.isfinite(epe) or (self.best is not None and epe >= self.best["epe_px"]):
            return
        self.best = {"epe_px": float(epe), "step": self.step, "level_epe_px": [float(e) for e in level_epes]}
        if len(groups) > 1:
            self.best["groups_level_epe_px"] = {label: [float(e) for e in levels] for label, levels in groups.items()}
        save_checkpoint(self.args.out / "best.pt", self.output_model, metadata={
            **self._checkpoint_metadata(), "best_validation": dict(self.best)})

    def _checkpoint_metadata(self) -> dict:
        args = self.args
        data = args.data if args.data != "synthetic" else f"stereonet_ros synthetic generator {args.synthetic_size}"
        return {"data": data, "iterations": self.step, "training_command": "stereonet_train " + " ".join(sys.argv[1:]),
                "last_validation_epe_px": self.log.last_epe, "trainer_version": __version__}

    def checkpoint(self) -> None:
        """train_state.pt (everything to resume exactly) and model.pt (a checkpoint for the node),
        each written atomically."""
        runtime, args = self.runtime, self.args
        crop_states = gather_from_ranks(self.crop_generator.get_state(), runtime)
        if not runtime.is_main:
            return
        state = {"format": STATE_FORMAT, "config": self.config.to_dict(), "model": self.model.state_dict(),
                 "optimizer": self.optimizer.state_dict(), "scheduler": self.scheduler.state_dict(),
                 "scaler": self.scaler.state_dict(), "step": self.step, "torch_rng": torch.get_rng_state(),
                 "crop_rng": crop_states, "args": args.saved()}
        if self.average is not None:
            state["average"] = self.average.state_dict()
        if self.best is not None:
            state["best"] = self.best
        temporary = args.out / "train_state.pt.tmp"
        torch.save(state, temporary)
        os.replace(temporary, args.out / "train_state.pt")
        save_checkpoint(args.out / "model.pt", self.output_model, metadata=self._checkpoint_metadata())
