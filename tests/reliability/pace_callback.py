"""Test helper loaded by the training subprocess: records each finished step and slows the
loop down so that a test can send a signal between two known steps."""

from __future__ import annotations

import time

import lightning.pytorch as pl


class StepPace(pl.Callback):
    def __init__(self, seconds: float, progress_file: str):
        self.seconds = float(seconds)
        self.progress_file = progress_file

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        if trainer.is_global_zero:
            with open(self.progress_file, "a") as f:
                f.write(f"{trainer.global_step}\n")
        time.sleep(self.seconds)
