"""The training loop of ``fuseseg train``: seeded, resumable bit-exactly, data-parallel under torchrun.

Reproducibility: the model is initialised under ``seed``; each epoch's order comes from
``DistributedSampler(seed=seed).set_epoch(epoch)`` (also in one process), cut into per-process batches; the
augmentation draws depend on (seed, epoch, frame name) only; the DataLoader gets a private generator so that
creating one (at an epoch start, or when resuming in the middle of one) never draws from the global RNG, which
dropout uses. A checkpoint stores the model, optimiser, scheduler, scaler, RNG states and the position (step,
epoch, batch within the epoch, the epoch's running loss); resuming skips the batches already done without loading
them. On CPU with deterministic kernels, N steps in one go and N/2 + resume + N/2 give bit-identical weights.

Stopping: the first Ctrl-C (SIGINT) finishes the current step, writes a checkpoint and exits with status 130; a
second one aborts at once. Checkpoint writes are atomic, so either way the last good checkpoint stays intact.

Guarded runs: a folder that holds a run is continued only with ``resume`` and replaced only with ``overwrite``;
while a trainer lives, it holds the folder's lock (:mod:`fuseseg.engine.run_folder`), so a second process
cannot write the same folder. Resuming refuses a configuration that differs from the checkpoint's in any key
that shapes the training (:data:`RESUME_FREE_KEYS` may change: the length of the run, logging, threads, ...)
unless ``allow_changed``; then every changed key is recorded in ``changes.jsonl`` and in the checkpoint, and
applied: a new learning rate, momentum, weight decay or schedule takes effect from the resumed step on (the
schedule's decays so far are kept), another optimiser starts with a fresh state, another batch size, data set
or process count continues the epoch after the frames already seen (the rest of the epoch when fewer than a
batch remain), another seed orders the epochs from here on.

Files in ``train.out_dir``: ``config.yaml`` (the resolved configuration), ``last.pt`` (latest checkpoint),
``best.pt`` (best validation mean IoU), ``metrics.jsonl`` and ``metrics.csv`` (one record per epoch),
``steps.jsonl`` (loss, learning rate and throughput every ``log_every`` steps: the loss curve), ``changes.jsonl``
(keys changed at a resume). Every file but the appended logs is written atomically; a log line cut short by a
kill is dropped (and said) when the run resumes.
"""

from __future__ import annotations

import csv
import io
import json
import math
import signal
import sys
import time
import weakref
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn
from torch.utils.data import DataLoader, Dataset, DistributedSampler, Sampler

from fuseseg.config import Config, config_to_dict, dump_yaml
from fuseseg.engine.atomic import append_line, clean_stale_temporaries, write_text
from fuseseg.engine.checkpoint import (
    WARP_ONLY_KEYS,
    CheckpointError,
    capture_rng,
    check_compatible,
    load_checkpoint,
    restore_rng,
    save_checkpoint,
)
from fuseseg.engine.data import build_dataset
from fuseseg.engine.distributed import World, all_reduce_sum
from fuseseg.engine.evaluate import evaluate_model
from fuseseg.engine.modeling import (
    amp_context,
    amp_dtype,
    build_from_config,
    model_inputs,
    seed_everything,
    set_deterministic,
)
from fuseseg.engine.run_folder import RUN_FILES, RunFolderError, RunLock, check_run_folder, clear_run

__all__ = ["EPOCH_FIELDS", "RESUME_FREE_KEYS", "TrainResult", "Trainer", "TrainingError", "changed_keys"]

#: Columns of metrics.csv (and keys of every metrics.jsonl record).
EPOCH_FIELDS = (
    "epoch",
    "step",
    "lr",
    "train_loss",
    "samples_per_s",
    "elapsed_s",
    "val_mean_iou",
    "val_iou_car",
    "val_iou_pedestrian",
    "val_iou_cyclist",
)


#: Keys a resumed run may change freely: how long it runs, what it logs and where, how it loads and evaluates.
RESUME_FREE_KEYS = frozenset(
    {
        "train.steps",
        "train.max_time_s",
        "train.progress",
        "train.log_every",
        "train.checkpoint_every",
        "train.eval_every_epochs",
        "train.threads",
        "train.device",
        "train.out_dir",
        "data.num_workers",
        "data.cache",
        "data.cache_dir",
        "eval.batch_size",
        "eval.only_in_image",
    }
)
# Checked by check_compatible (the weights depend on them, or the warp that was trained with): never "allowed".
_MODEL_KEYS = frozenset(f"model.{k}" for k in ("variant", "crf", "crf_iterations", *WARP_ONLY_KEYS))


class TrainingError(RuntimeError):
    """Training cannot go on (e.g. the loss became non-finite)."""


def _flatten(values: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in values.items():
        if isinstance(value, dict) and key != "synthetic_options":
            out.update(_flatten(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def changed_keys(stored: dict[str, Any], cfg: Config) -> dict[str, tuple[Any, Any]]:
    """``{key: (checkpoint's value, configuration's value)}`` for every key that shapes the training and differs.

    Keys of :data:`RESUME_FREE_KEYS` and the model keys :func:`~fuseseg.engine.checkpoint.check_compatible`
    judges are left out; a key the checkpoint's configuration does not hold (written before it existed) is too.
    """
    old, new = _flatten(stored), _flatten(config_to_dict(cfg))
    skip = RESUME_FREE_KEYS | _MODEL_KEYS
    norm = lambda v: list(v) if isinstance(v, tuple) else v  # noqa: E731  # YAML / JSON give lists
    return {k: (old[k], new[k]) for k in new if k in old and k not in skip and norm(old[k]) != norm(new[k])}


@dataclass
class TrainResult:
    """What a finished (or stopped) run reports."""

    step: int
    epoch: int
    status: str  # "finished", "interrupted", "time limit"
    last_checkpoint: Path | None
    val: dict[str, Any] | None
    history: list[dict[str, Any]]


class _BatchSampler(Sampler[list[int]]):
    """One epoch of per-process batches from a DistributedSampler, starting at batch ``start`` (for resumes)."""

    def __init__(self, sampler: DistributedSampler, batch_size: int, start: int = 0) -> None:
        self.sampler, self.batch_size, self.start = sampler, batch_size, start

    def __len__(self) -> int:
        return max(0, len(self.sampler) // self.batch_size - self.start)  # type: ignore[arg-type]

    def __iter__(self) -> Iterator[list[int]]:
        order = list(self.sampler)
        full = len(order) // self.batch_size  # drop the last incomplete batch: every step sees a full batch
        for b in range(self.start, full):
            yield order[b * self.batch_size : (b + 1) * self.batch_size]


def _unwrap(model: nn.Module) -> nn.Module:
    return model.module if isinstance(model, nn.parallel.DistributedDataParallel) else model


class Trainer:
    """Trains one configuration.

    Args:
        cfg: the configuration.
        world: the torchrun world (one process by default).
        resume: continue from this checkpoint (``True``: ``out_dir/last.pt``).
        overwrite: replace the run in ``out_dir`` (its checkpoints and logs are deleted).
        allow_changed: resume although training keys differ from the checkpoint's (recorded; see the module
            docstring).
        checkpoint: ``resume``'s checkpoint as :func:`~fuseseg.engine.checkpoint.load_checkpoint` returned it,
            when the caller has read it already (the CLI reads it for its configuration): it is not read twice.

    Raises:
        RunFolderError: ``out_dir`` holds a run and neither ``resume`` nor ``overwrite`` is set, or another
            process is writing it.
        CheckpointError: the checkpoint cannot be resumed with this configuration (the message names every
            differing key).
    """

    def __init__(
        self,
        cfg: Config,
        world: World | None = None,
        resume: Path | bool | None = None,
        *,
        overwrite: bool = False,
        allow_changed: bool = False,
        checkpoint: dict[str, Any] | None = None,
    ) -> None:
        self.cfg = cfg
        self.world = world or World()
        self.out_dir = Path(cfg.train.out_dir)
        self.allow_changed = allow_changed
        self.changes: list[dict[str, Any]] = []
        self._lock = RunLock(self.out_dir)
        self._take_folder(bool(resume), overwrite)
        try:
            self._set_up(resume, checkpoint)
        except BaseException:
            self.close()  # nothing was trained: the folder is free again at once
            raise

    # ------------------------------------------------------------------------------------------------ set-up
    def _set_up(self, resume: Path | bool | None, checkpoint: dict[str, Any] | None) -> None:
        cfg = self.cfg
        if cfg.train.batch_size % self.world.world_size:
            raise ValueError(
                f"train.batch_size {cfg.train.batch_size} is not divisible by the {self.world.world_size} processes"
            )
        self.local_batch = cfg.train.batch_size // self.world.world_size
        if cfg.train.threads:
            torch.set_num_threads(cfg.train.threads)
        set_deterministic(cfg.train.deterministic)
        self.device = self.world.device
        self.amp = amp_dtype(cfg.train.amp, self.device)
        seed_everything(cfg.seed)

        self.train_set = build_dataset(cfg.data, "train", train=True, seed=cfg.seed)
        self.val_set = build_dataset(cfg.data, "val", train=False) if self._has_val() else None
        if len(self.train_set) < cfg.train.batch_size:
            raise ValueError(
                f"the training set has {len(self.train_set)} frames, fewer than train.batch_size {cfg.train.batch_size}"
            )
        self.sampler = DistributedSampler(
            self.train_set,
            num_replicas=self.world.world_size,
            rank=self.world.rank,
            shuffle=True,
            seed=cfg.seed,
            drop_last=True,
        )
        self.steps_per_epoch = len(self.sampler) // self.local_batch

        seed_everything(cfg.seed)  # the initialisation does not depend on how much the data set construction drew
        model = build_from_config(cfg.model).to(self.device)
        self.model: nn.Module = model
        if self.world.distributed:
            self.model = nn.parallel.DistributedDataParallel(
                model, device_ids=[self.device.index] if self.device.type == "cuda" else None
            )
        from fuseseg.models import SegmentationLoss

        self.criterion = SegmentationLoss(cfg.loss.class_weights, cfg.loss.coefficient).to(self.device)
        self.optimizer = self._optimizer(model)
        self.scheduler = torch.optim.lr_scheduler.StepLR(
            self.optimizer, step_size=cfg.optim.lr_step, gamma=cfg.optim.lr_gamma
        )
        self.scaler = torch.amp.GradScaler(self.device.type, enabled=self.amp == torch.float16)

        self.step = 0
        self.epoch = 0
        self.batch_in_epoch = 0
        self.epoch_loss = [0.0, 0]  # running sum and count of the current epoch (checkpointed)
        self.best = -math.inf
        self.history: list[dict[str, Any]] = []
        self._stop_requested = False
        self._interrupts = 0
        self.last_checkpoint: Path | None = None
        if resume:
            self._resume(self.out_dir / "last.pt" if resume is True else Path(resume), checkpoint)

    def _take_folder(self, resume: bool, overwrite: bool) -> None:
        """The guard and the lock (rank 0 locks; every rank stops if it could not)."""
        check_run_folder(self.out_dir, resume, overwrite)
        error: RunFolderError | None = None
        if self.world.is_main:
            try:
                self._lock.acquire()
            except RunFolderError as e:
                error = e
        if self._agree(error is not None):
            raise error or RunFolderError(f"rank 0 could not lock {self.out_dir}")
        weakref.finalize(self, self._lock.release)  # a trainer dropped without fit() frees the folder too
        if not self.world.is_main:
            return
        if self._lock.took_over:
            info = self._lock.took_over
            print(f"fuseseg: {self.out_dir}: took over the lock of process {info.get('pid')} (no longer running)",
                  file=sys.stderr)  # fmt: skip
        # Holding the lock, no other process writes here: any temporary file of a run file is a leftover (also
        # one named by an older version, without its writer's pid).
        leftovers = set(clean_stale_temporaries(self.out_dir))
        for name in RUN_FILES:
            for path in self.out_dir.glob(f".{name}.*.tmp"):
                path.unlink(missing_ok=True)
                leftovers.add(path)
        for path in sorted(leftovers):
            print(f"fuseseg: removed {path} (left by an interrupted write)", file=sys.stderr)
        if overwrite:
            removed = clear_run(self.out_dir)
            if removed:
                print(f"fuseseg: --overwrite: deleted {', '.join(p.name for p in removed)} in {self.out_dir}",
                      file=sys.stderr)  # fmt: skip

    def close(self) -> None:
        """Release the run folder (also done at the end of :meth:`fit` and when the trainer is collected)."""
        self._lock.release()

    def _has_val(self) -> bool:
        if self.cfg.data.source == "synthetic":
            return self.cfg.data.synthetic_val_samples > 0
        return bool(self.cfg.data.val_split)

    def _optimizer(self, model: nn.Module) -> torch.optim.Optimizer:
        o = self.cfg.optim
        params = [p for p in model.parameters() if p.requires_grad]
        if o.name == "sgd":
            return torch.optim.SGD(params, lr=o.lr, momentum=o.momentum, weight_decay=o.weight_decay)
        return torch.optim.AdamW(params, lr=o.lr, betas=tuple(o.betas), weight_decay=o.weight_decay)  # type: ignore[arg-type]

    def _resume(self, path: Path, ckpt: dict[str, Any] | None = None) -> None:
        # On the CPU: the RNG states must stay there; load_state_dict moves weights and optimiser state to the model.
        ckpt = load_checkpoint(path, map_location="cpu") if ckpt is None else ckpt
        check_compatible(ckpt, self.cfg, path)
        for key in ("optimizer", "scheduler", "step", "epoch", "batch_in_epoch", "rng"):
            if key not in ckpt:
                raise CheckpointError(f"checkpoint {path} cannot resume training: it lacks {key!r} (an export?)")
        changed = changed_keys(ckpt["config"], self.cfg)
        stored_world = int(ckpt.get("world_size", 1))
        if stored_world != self.world.world_size:
            changed["processes (torchrun)"] = (stored_world, self.world.world_size)
        fresh_optimizer = not self._optimizer_state_fits(ckpt["optimizer"])
        if fresh_optimizer and "optim.name" not in changed:
            changed["optimizer state"] = ("of another optimiser", self.cfg.optim.name)
        if changed and not self.allow_changed:
            listed = ", ".join(f"{k} ({a!r} -> {b!r})" for k, (a, b) in changed.items())
            raise CheckpointError(
                f"cannot resume from {path}: the configuration differs from the run's in {listed}. Resume with the "
                "run's values (leave out --config and those --set: the checkpoint's configuration is used), or "
                "pass --allow-changed to continue with the new ones (each change is recorded in changes.jsonl)"
            )
        _unwrap(self.model).load_state_dict(ckpt["model"])
        if not fresh_optimizer:
            self.optimizer.load_state_dict(ckpt["optimizer"])
        self.scheduler.load_state_dict(ckpt["scheduler"])
        if ckpt.get("scaler"):  # empty when saved without fp16 autocast
            self.scaler.load_state_dict(ckpt["scaler"])
        self.step, self.epoch, self.batch_in_epoch = int(ckpt["step"]), int(ckpt["epoch"]), int(ckpt["batch_in_epoch"])
        self.epoch_loss = list(ckpt.get("epoch_loss", [0.0, 0]))
        self.best = float(ckpt.get("best", -math.inf))
        self.history = list(ckpt.get("history", []))
        self.changes = list(ckpt.get("changes", []))
        # Each process restores its own generators (dropout masks differ per rank and must continue as they were).
        rng = ckpt["rng"]
        restore_rng(rng[min(self.world.rank, len(rng) - 1)] if isinstance(rng, list) else rng)
        self.last_checkpoint = path
        notes: list[str] = []
        if changed:
            notes = self._apply_changes(ckpt, changed, fresh_optimizer)
            record = {"step": self.step, "checkpoint": str(path), "changed": {k: list(v) for k, v in changed.items()},
                      "notes": notes}  # fmt: skip
            self.changes.append(record)
        if self.world.is_main:
            self._trim_logs()
            if changed:
                append_line(self.out_dir / "changes.jsonl", json.dumps(record, default=str))
                for key, (a, b) in changed.items():
                    print(f"fuseseg: resuming with {key} {a!r} -> {b!r} (--allow-changed; recorded)", file=sys.stderr)
                for note in notes:
                    print(f"fuseseg: {note}", file=sys.stderr)

    def _optimizer_state_fits(self, state: dict[str, Any]) -> bool:
        """Whether a stored optimiser state is one of this optimiser (SGD's has momentum, AdamW's betas)."""
        groups = state.get("param_groups") or [{}]
        ours = self.optimizer.param_groups
        return len(groups) == len(ours) and all(set(g) == set(o) for g, o in zip(groups, ours))

    def _apply_changes(self, ckpt: dict[str, Any], changed: dict[str, Any], fresh_optimizer: bool) -> list[str]:
        """Make the resumed state follow the new configuration (see the module docstring); returns what was done."""
        o, notes = self.cfg.optim, []
        if fresh_optimizer:
            was = ckpt["config"]["optim"].get("name", "another optimiser")
            notes.append(f"the optimiser's state (momentum / moments) starts fresh: the run used {was}")
        for group in self.optimizer.param_groups:
            group["weight_decay"] = o.weight_decay
            if "momentum" in group:
                group["momentum"] = o.momentum
            if "betas" in group:
                group["betas"] = tuple(o.betas)
        if fresh_optimizer or {"optim.lr", "optim.lr_step", "optim.lr_gamma"} & set(changed):
            # The new base rate and decay, with the decays due by this step (StepLR's closed form); an unchanged
            # schedule of a loaded optimiser keeps the stored rate, bit for bit.
            self.scheduler.step_size, self.scheduler.gamma = o.lr_step, o.lr_gamma
            self.scheduler.base_lrs = [o.lr for _ in self.optimizer.param_groups]
            rate = o.lr * o.lr_gamma ** (self.scheduler.last_epoch // o.lr_step)
            for group in self.optimizer.param_groups:
                group["lr"] = rate
            self.scheduler._last_lr = [rate for _ in self.optimizer.param_groups]  # what get_last_lr() reports
        old_batch = int(ckpt["config"]["train"]["batch_size"])
        if any(k.startswith(("data.", "train.batch_size", "processes")) for k in changed) or "seed" in changed:
            seen = self.batch_in_epoch * old_batch  # frames of this epoch already trained on, counted globally
            batch = -(-seen // self.cfg.train.batch_size)  # the next batch that holds no frame seen this epoch
            if batch >= self.steps_per_epoch:
                notes.append(f"epoch {self.epoch + 1} ends here: fewer than a batch of its frames remain")
                self.epoch, self.batch_in_epoch, self.epoch_loss = self.epoch + 1, 0, [0.0, 0]
            elif batch != self.batch_in_epoch:
                notes.append(f"epoch {self.epoch + 1} continues at batch {batch + 1} of {self.steps_per_epoch} "
                             f"({seen} of its frames were trained on in batches of {old_batch})")  # fmt: skip
                self.batch_in_epoch = batch
        return notes

    def _trim_logs(self) -> None:
        """Drop log records past the resumed step (written after the checkpoint by the interrupted run).

        A last line cut short (the run was killed while appending) is dropped with a note; a damaged line
        elsewhere is an error naming the file and line.
        """
        for name in ("steps.jsonl", "metrics.jsonl"):
            path = self.out_dir / name
            if path.is_file():
                write_text(path, "".join(json.dumps(r) + "\n" for r in _read_jsonl(path) if r["step"] <= self.step))
        csv_path = self.out_dir / "metrics.csv"
        if csv_path.is_file():
            with csv_path.open(newline="") as f:
                rows = [r for r in csv.DictReader(f) if r.get("step", "").isdigit() and int(r["step"]) <= self.step]
            self._write_csv(rows)

    # ------------------------------------------------------------------------------------------------ logging
    def _write_csv(self, rows: list[dict[str, Any]]) -> None:
        text = io.StringIO()
        writer = csv.DictWriter(text, fieldnames=EPOCH_FIELDS, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
        write_text(self.out_dir / "metrics.csv", text.getvalue())

    def _append_jsonl(self, name: str, record: dict[str, Any]) -> None:
        if self.world.is_main:
            append_line(self.out_dir / name, json.dumps(record))

    # ------------------------------------------------------------------------------------------------ checkpoint
    def _payload(self) -> dict[str, Any]:
        rng = capture_rng()
        if self.world.distributed:
            gathered: list[Any] = [None] * self.world.world_size
            torch.distributed.all_gather_object(gathered, rng)
            rng = gathered
        return {
            "variant": self.cfg.model.variant,
            "model": _unwrap(self.model).state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "scaler": self.scaler.state_dict(),
            "step": self.step,
            "epoch": self.epoch,
            "batch_in_epoch": self.batch_in_epoch,
            "epoch_loss": list(self.epoch_loss),
            "best": self.best,
            "history": self.history,
            "config": config_to_dict(self.cfg),
            "rng": rng,
            "world_size": self.world.world_size,
            "changes": self.changes,
        }

    def save(self, name: str = "last.pt") -> Path | None:
        """Write a checkpoint (rank 0 writes; every rank takes part in gathering the RNG states)."""
        payload = self._payload()
        path = None
        if self.world.is_main:
            path = save_checkpoint(self.out_dir / name, payload)
            if name == "last.pt":
                self.last_checkpoint = path
        return path

    # ------------------------------------------------------------------------------------------------ loop
    def _loader(self) -> DataLoader:
        from fuseseg.data import collate

        self.sampler.set_epoch(self.epoch)
        self.train_set.set_epoch(self.epoch)  # type: ignore[attr-defined]
        return DataLoader(
            self.train_set,
            batch_sampler=_BatchSampler(self.sampler, self.local_batch, self.batch_in_epoch),
            num_workers=self.cfg.data.num_workers,
            collate_fn=collate,
            generator=torch.Generator().manual_seed(self.cfg.seed),  # never the global RNG (see module docstring)
        )

    def _train_step(self, batch: dict[str, Any]) -> float:
        inputs = model_inputs(batch, self.device, self.model)
        labels = batch["labels"].to(self.device)
        mask = inputs["mask"] & (labels >= 0)
        with amp_context(self.amp, self.device):
            logits = self.model(**inputs)
        loss = self.criterion(logits.float(), labels, mask)
        if not bool(torch.isfinite(loss)):
            raise TrainingError(
                f"the loss became {float(loss)} at step {self.step + 1}; nothing after the last checkpoint "
                f"({self.last_checkpoint}) was kept. Lower optim.lr or keep optim.grad_clip on."
            )
        self.optimizer.zero_grad(set_to_none=True)
        self.scaler.scale(loss).backward()
        if self.cfg.optim.grad_clip > 0:
            self.scaler.unscale_(self.optimizer)
            nn.utils.clip_grad_norm_(self.model.parameters(), self.cfg.optim.grad_clip)
        self.scaler.step(self.optimizer)
        self.scaler.update()
        self.scheduler.step()
        return float(loss.detach())

    def _mean_over_ranks(self, value: float) -> float:
        if not self.world.distributed:
            return value
        t = torch.tensor([value], dtype=torch.float64)
        return float(all_reduce_sum(t, self.world)[0]) / self.world.world_size

    def _evaluate(self) -> dict[str, Any] | None:
        if self.val_set is None or len(self.val_set) == 0:
            return None
        state = capture_rng()  # evaluation draws nothing today; keep it that way for the bit-exact resume
        result = evaluate_model(
            _unwrap(self.model),
            self.val_set,
            batch_size=self.cfg.eval.batch_size,
            device=self.device,
            world=self.world,
            amp=self.amp,
            num_workers=self.cfg.data.num_workers,
        )
        restore_rng(state)
        key = "in_image" if self.cfg.eval.only_in_image else "all"
        return result[key].summary()

    def _end_epoch(self, started: float, steps_done: int) -> dict[str, Any]:
        total, count = self.epoch_loss
        total = self._mean_over_ranks(total)
        elapsed = time.perf_counter() - started
        record: dict[str, Any] = {
            "epoch": self.epoch + 1,
            "step": self.step,
            "lr": self.optimizer.param_groups[0]["lr"],
            "train_loss": total / max(count, 1),
            "samples_per_s": steps_done * self.cfg.train.batch_size / max(elapsed, 1e-9),
            "elapsed_s": elapsed,
        }
        every = self.cfg.train.eval_every_epochs
        if every and (self.epoch + 1) % every == 0:
            val = self._evaluate()
            if val is not None:
                record["val_mean_iou"] = val["mean_iou"]
                for name in ("car", "pedestrian", "cyclist"):
                    record[f"val_iou_{name}"] = val["iou"][name]
        return record

    def _on_sigint(self, signum: int, frame: Any) -> None:
        self._interrupts += 1
        if self._interrupts > 1:
            raise KeyboardInterrupt
        self._stop_requested = True
        if self.world.is_main:
            print("\nfuseseg: interrupt: finishing this step and writing a checkpoint (Ctrl-C again to abort)")

    def _agree(self, flag: bool) -> bool:
        """True on every rank if it is true on any (so that all processes stop at the same step)."""
        if not self.world.distributed:
            return flag
        t = torch.tensor([1.0 if flag else 0.0])
        return bool(all_reduce_sum(t, self.world)[0] > 0)

    def fit(self) -> TrainResult:
        """Train until ``train.steps`` (or a stop request / the time limit); see the module docstring."""
        cfg = self.cfg
        if self.world.is_main:
            write_text(self.out_dir / "config.yaml", dump_yaml(cfg))
        previous = signal.getsignal(signal.SIGINT)
        try:
            signal.signal(signal.SIGINT, self._on_sigint)
        except ValueError:  # not the main thread (e.g. an embedding application): keep its handler
            previous = None
        status = "finished"
        started = time.perf_counter()
        try:
            status = self._loop(started)
        finally:
            if previous is not None:
                signal.signal(signal.SIGINT, previous)
            self.close()
        val = self.history[-1] if self.history else None
        return TrainResult(self.step, self.epoch, status, self.last_checkpoint, val, self.history)

    def _loop(self, started: float) -> str:
        cfg = self.cfg
        if self.step >= cfg.train.steps and self.step > 0:  # a resumed run that is done: no second final evaluation
            if self.world.is_main:
                print(f"fuseseg: the run is at step {self.step} and train.steps is {cfg.train.steps}: nothing to "
                      "train (raise train.steps to continue it)", file=sys.stderr)  # fmt: skip
            return "finished"
        progress = None
        if cfg.train.progress and self.world.is_main:
            from tqdm import tqdm

            progress = tqdm(total=cfg.train.steps, initial=self.step, desc=cfg.model.variant, unit="step")
        status = "finished"
        epoch_started, epoch_steps = time.perf_counter(), 0
        window_start, window_steps, window_loss = time.perf_counter(), 0, 0.0
        try:
            while self.step < cfg.train.steps and status == "finished":
                if self.batch_in_epoch >= self.steps_per_epoch:  # nothing left of this epoch: the next one
                    self.epoch, self.batch_in_epoch, self.epoch_loss = self.epoch + 1, 0, [0.0, 0]
                for batch in self._loader():
                    loss = self._train_step(batch)
                    self.step += 1
                    self.batch_in_epoch += 1
                    self.epoch_loss[0] += loss
                    self.epoch_loss[1] += 1
                    epoch_steps += 1
                    window_steps += 1
                    window_loss += loss
                    if self.step % cfg.train.log_every == 0 or self.step == cfg.train.steps:
                        now = time.perf_counter()
                        rate = window_steps * cfg.train.batch_size / max(now - window_start, 1e-9)
                        mean_loss = self._mean_over_ranks(window_loss / window_steps)
                        lr = self.optimizer.param_groups[0]["lr"]
                        self._append_jsonl(
                            "steps.jsonl", {"step": self.step, "loss": mean_loss, "lr": lr, "samples_per_s": rate}
                        )
                        if progress is not None:
                            progress.set_postfix(loss=f"{mean_loss:.3f}", lr=f"{lr:.2g}", samples_s=f"{rate:.1f}")
                        window_start, window_steps, window_loss = now, 0, 0.0
                    if progress is not None:
                        progress.update(1)
                    epoch_done = self.batch_in_epoch == self.steps_per_epoch
                    if epoch_done:
                        record = self._end_epoch(epoch_started, epoch_steps)
                        self.history.append(record)
                        self._log_epoch(record, progress)
                        self.epoch += 1
                        self.batch_in_epoch = 0
                        self.epoch_loss = [0.0, 0]
                        epoch_started, epoch_steps = time.perf_counter(), 0
                    if self._agree(self._stop_requested):
                        status = "interrupted"
                    elif cfg.train.max_time_s is not None and self._agree(
                        time.perf_counter() - started > cfg.train.max_time_s
                    ):
                        status = "time limit"
                    if (
                        self.step % cfg.train.checkpoint_every == 0
                        or self.step == cfg.train.steps
                        or status != "finished"
                    ):
                        self.save("last.pt")
                    if status != "finished" or self.step >= cfg.train.steps or epoch_done:
                        break  # a finished epoch starts a new loader (new order, new augmentation draws)
        finally:
            if progress is not None:
                progress.close()
        if status == "finished" and self.history and self.history[-1]["step"] != self.step:
            # The run ended inside an epoch: evaluate the final weights too.
            val = self._evaluate()
            if val is not None:
                record = {"epoch": self.epoch + 1, "step": self.step, "lr": self.optimizer.param_groups[0]["lr"]}
                record.update({"val_mean_iou": val["mean_iou"]})
                record.update({f"val_iou_{n}": val["iou"][n] for n in ("car", "pedestrian", "cyclist")})
                self.history.append(record)
                self._log_epoch(record, None)
        elif status == "finished" and not self.history:
            val = self._evaluate()
            if val is not None:
                record = {"epoch": self.epoch, "step": self.step, "val_mean_iou": val["mean_iou"]}
                record.update({f"val_iou_{n}": val["iou"][n] for n in ("car", "pedestrian", "cyclist")})
                self.history.append(record)
                self._log_epoch(record, None)
        return status

    def _log_epoch(self, record: dict[str, Any], progress: Any) -> None:
        if not self.world.is_main:
            self._maybe_best(record)
            return
        self._append_jsonl("metrics.jsonl", record)
        csv_path = self.out_dir / "metrics.csv"
        rows = list(csv.DictReader(csv_path.open())) if csv_path.is_file() else []
        self._write_csv([*rows, record])
        parts = [f"epoch {record['epoch']}", f"step {record['step']}"]
        if "train_loss" in record:
            parts.append(f"loss {record['train_loss']:.3f}")
        if "val_mean_iou" in record:
            parts.append(
                "val IoU car {:.1f} ped {:.1f} cyc {:.1f} mean {:.1f}".format(
                    *(100 * (record[f"val_iou_{n}"] or 0.0) for n in ("car", "pedestrian", "cyclist")),
                    100 * record["val_mean_iou"],
                )
            )
        message = " | ".join(parts)
        if progress is not None:
            progress.write(message)
        else:
            print(message)
        self._maybe_best(record)

    def _maybe_best(self, record: dict[str, Any]) -> None:
        score = record.get("val_mean_iou")
        if score is not None and score > self.best:
            self.best = float(score)
            self.save("best.pt")


def train(cfg: Config, world: World | None = None, resume: Path | bool | None = None, **options: bool) -> TrainResult:
    """Build a :class:`Trainer` (``options``: ``overwrite``, ``allow_changed``) and run it."""
    return Trainer(cfg, world, resume, **options).fit()


def _read_jsonl(path: Path) -> list[dict[str, Any]]:
    """The records of a JSON-lines log; a last line cut short is dropped (and said)."""
    lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    records = []
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
            if not isinstance(record, dict) or not isinstance(record.get("step"), int):
                raise ValueError("not a record with a step")
        except ValueError as error:
            if number == len(lines):
                print(f"fuseseg: {path}: dropped line {number}, cut short by an interrupted write", file=sys.stderr)
                break
            raise TrainingError(
                f"{path}: line {number} is damaged ({error}); fix or delete the line (it is a log: the checkpoint "
                "does not depend on it) and resume"
            ) from None
        records.append(record)
    return records


def build_eval_set(cfg: Config) -> Dataset:
    """The validation set of a configuration (for ``fuseseg evaluate``)."""
    return build_dataset(cfg.data, "val", train=False)
