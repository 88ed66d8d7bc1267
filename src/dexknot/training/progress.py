"""Training progress as log lines: step, rate and ETA every so many seconds.

Lightning's progress bar writes carriage-return updates to stdout, which a log file (``nohup``,
``dvc repro > log``, CI) buffers and shows as nothing for the hour a policy trains. This callback
logs one ordinary line per interval instead, beside the bar.
"""

from __future__ import annotations

import logging
import time
from typing import Any

import pytorch_lightning as pl

__all__ = ["ProgressLines"]


class ProgressLines(pl.Callback):
    """Logs ``<label>: step s / S (p %), epoch e / E, r steps/s, ETA m min`` every ``every_s`` seconds of
    training and once at its end; ``every_s`` 0 logs nothing.

    Rate and ETA count only this fit's steps (a resumed fit starts its clock at its own first step).
    """

    def __init__(self, label: str, every_s: float, logger: logging.Logger | None = None,
                 clock: Any = time.perf_counter) -> None:
        self.label, self.every_s, self.clock = label, float(every_s), clock
        self._log = logger or logging.getLogger(__name__)
        self._start = self._last = 0.0
        self._first_step = 0

    def on_train_start(self, trainer: pl.Trainer, module: pl.LightningModule) -> None:
        self._start = self._last = self.clock()
        self._first_step = int(trainer.global_step)

    def line(self, trainer: pl.Trainer, now: float) -> str:
        """The progress line at ``trainer``'s current step and clock reading ``now``."""
        step, total = int(trainer.global_step), int(trainer.estimated_stepping_batches)
        elapsed = max(now - self._start, 1e-9)
        rate = (step - self._first_step) / elapsed
        eta = f"{(total - step) / rate / 60:.1f} min" if rate > 0 else "-"
        share = 100.0 * step / total if total > 0 else 0.0
        epoch = min(trainer.current_epoch + 1, trainer.max_epochs)  # past the last one once the fit has ended
        return (f"{self.label}: step {step} / {total} ({share:.0f} %), epoch {epoch} / "
                f"{trainer.max_epochs}, {rate:.2f} steps/s, ETA {eta}")

    def on_train_batch_end(self, trainer: pl.Trainer, module: pl.LightningModule, outputs: Any, batch: Any,
                           batch_idx: int) -> None:
        if self.every_s <= 0 or not trainer.is_global_zero:
            return
        now = self.clock()
        if now - self._last >= self.every_s:
            self._last = now
            self._log.info(self.line(trainer, now))

    def on_train_end(self, trainer: pl.Trainer, module: pl.LightningModule) -> None:
        if self.every_s > 0 and trainer.is_global_zero:
            self._log.info(self.line(trainer, self.clock()))
