"""The trainer's log: log.csv in the run folder (and TensorBoard when installed), kept whole across
resumes (each step once)."""

from __future__ import annotations

import csv
import os
import pathlib

from stereonet_ros.training.validation import describe


def _drop_rows_after(path: pathlib.Path, step: int) -> None:
    """Keep the log's rows up to ``step``: rows past it came from a run stopped between two
    checkpoints, whose steps the resumed run makes again (each step once in the log)."""
    with open(path, newline="") as handle:
        rows = list(csv.reader(handle))
    kept = rows[:1] + [row for row in rows[1:] if row and row[0].isdigit() and int(row[0]) <= step]
    if len(kept) < len(rows):
        temporary = path.with_name(path.name + ".tmp")
        with open(temporary, "w", newline="") as handle:
            csv.writer(handle).writerows(kept)
        os.replace(temporary, path)  # never a half-written log


class TrainingLog:
    """log.csv (step, mean loss, lr, validation EPE in px, minutes, per-level and per-kind EPE) and
    TensorBoard events when installed; rank 0 only (``enabled``)."""

    def __init__(self, out: pathlib.Path, *, enabled: bool, resumed_at: int | None) -> None:
        """resumed_at: the step a resumed run starts from (None: a new run, a new log)."""
        self.enabled, self.last_epe, self.writer, self.file = enabled, None, None, None
        if not enabled:
            return
        path = out / "log.csv"
        new = resumed_at is None or not path.exists()
        if not new:
            _drop_rows_after(path, resumed_at)
        self.file = open(path, "w" if new else "a", newline="")
        self.csv = csv.writer(self.file)
        if new:
            self.csv.writerow(["step", "loss", "lr", "val_epe_px", "minutes", "val_level_epe_px", "val_kinds"])
        try:
            from torch.utils.tensorboard import SummaryWriter
            self.writer = SummaryWriter(str(out / "tensorboard"))
        except Exception:  # tensorboard not installed: CSV only
            self.writer = None

    def write(self, step: int, loss: float, lr: float, epe: float | None, elapsed: float,
              level_epes: list[float] | None = None, groups: dict[str, list[float]] | None = None) -> None:
        if not self.enabled:
            return
        if epe is not None:
            self.last_epe = epe
        levels = "/".join(f"{e:.3f}" for e in level_epes) if level_epes else ""
        self.csv.writerow([step, f"{loss:.5f}", f"{lr:.3e}", "" if epe is None else f"{epe:.4f}", f"{elapsed / 60:.2f}",
                           levels, describe(groups) if groups else ""])
        self.file.flush()
        if self.writer:
            self.writer.add_scalar("loss", loss, step)
            if epe is not None:
                self.writer.add_scalar("val_epe", epe, step)

    def close(self) -> None:
        if self.file:
            self.file.close()
        if self.writer:
            self.writer.close()
