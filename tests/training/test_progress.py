"""Training progress as log lines: one per interval with step, rate and ETA, and one at the end."""

from __future__ import annotations

import logging

import pytest
import pytorch_lightning as pl
import torch
from torch.utils.data import DataLoader, TensorDataset

from dexknot.training.progress import ProgressLines


class _Regression(pl.LightningModule):
    def __init__(self) -> None:
        super().__init__()
        self.layer = torch.nn.Linear(2, 1)

    def training_step(self, batch, batch_idx):
        x, y = batch
        return torch.nn.functional.mse_loss(self.layer(x), y)

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.01)


class _Clock:
    """25 s pass at every reading."""

    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        self.now += 25.0
        return self.now


def _fit(callback: ProgressLines, epochs: int = 2) -> None:
    data = TensorDataset(torch.randn(12, 2), torch.randn(12, 1))
    trainer = pl.Trainer(max_epochs=epochs, logger=False, callbacks=[callback], enable_progress_bar=False,
                         enable_checkpointing=False, enable_model_summary=False, accelerator="cpu")
    trainer.fit(_Regression(), DataLoader(data, batch_size=4))


def test_a_line_per_interval_with_rate_and_eta_and_one_at_the_end(caplog: pytest.LogCaptureFixture) -> None:
    log = logging.getLogger("test_progress")
    with caplog.at_level(logging.INFO, logger="test_progress"):
        _fit(ProgressLines("train_policy@dexknot", 60.0, log, clock=_Clock()))
    lines = [r.getMessage() for r in caplog.records if r.name == "test_progress"]
    # 6 steps; the clock reads 25 s at the start and 25 s more at each batch: a line at steps 3 and 6
    # (75 s since the last), and one at the end
    assert len(lines) == 3, lines
    assert lines[0] == "train_policy@dexknot: step 3 / 6 (50 %), epoch 1 / 2, 0.04 steps/s, ETA 1.2 min"
    assert lines[1].startswith("train_policy@dexknot: step 6 / 6 (100 %), epoch 2 / 2, ")
    assert lines[2].startswith("train_policy@dexknot: step 6 / 6 (100 %), epoch 2 / 2, ") and "ETA 0.0 min" in lines[2]


def test_every_zero_logs_nothing(caplog: pytest.LogCaptureFixture) -> None:
    log = logging.getLogger("test_progress_off")
    with caplog.at_level(logging.INFO, logger="test_progress_off"):
        _fit(ProgressLines("train", 0.0, log, clock=_Clock()), epochs=1)
    assert not [r for r in caplog.records if r.name == "test_progress_off"]
