"""Validation previews (modules/previews.py, issue 12): a tiny fit with the TensorBoard logger
writes ground truth | reconstruction as a GIF image summary + contact sheet on every n-th
validation, nothing when disabled or without a video logger, and a failing renderer only
warns. The wandb path gets a GIF file and the sheet."""

from __future__ import annotations

import functools
import io

import lightning.pytorch as pl
import numpy as np
import pytest
import torch
from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger, WandbLogger
from PIL import Image

from amm_lightning.modules import previews
from amm_lightning.modules.vae_module import VAELitModule
from module_test_utils import ListDataModule, StandInVAE, padded_batch

SIZE = 32


def _fit(tmp_path, logger, epochs: int = 3, **kw) -> VAELitModule:
    torch.manual_seed(0)
    module = VAELitModule(net=StandInVAE(), optimizer=functools.partial(torch.optim.AdamW, lr=1e-3),
                          ema_decay=None, preview_size=SIZE, **kw)
    batch = padded_batch()
    trainer = pl.Trainer(default_root_dir=tmp_path, accelerator="cpu", devices=1, logger=logger,
                         max_epochs=epochs, num_sanity_val_steps=1, enable_progress_bar=False,
                         enable_model_summary=False, enable_checkpointing=False, log_every_n_steps=1)
    trainer.fit(module, datamodule=ListDataModule([batch], [batch, padded_batch(frames=(11, 16))]))
    return module


def _images(log_dir) -> dict:
    from tensorboard.backend.event_processing.event_accumulator import IMAGES, EventAccumulator

    acc = EventAccumulator(str(log_dir), size_guidance={IMAGES: 0})
    acc.Reload()
    return {tag: acc.Images(tag) for tag in acc.Tags()[IMAGES]}


def test_tensorboard_gets_a_gif_and_a_sheet_every_nth_validation(tmp_path):
    logger = TensorBoardLogger(tmp_path, name="tb", version=0)
    _fit(tmp_path, logger, epochs=3, preview_every_n_val=2)
    images = _images(logger.log_dir)
    assert set(images) == {"val/preview", "val/preview_sheet"}
    # validations 0 and 2 of 3 (the sanity check does not count), after steps 1 and 3
    assert [e.step for e in images["val/preview"]] == [1, 3]
    assert [e.step for e in images["val/preview_sheet"]] == [1, 3]
    event = images["val/preview"][0]
    assert event.encoded_image_string[:4] == b"GIF8"
    gif = Image.open(io.BytesIO(event.encoded_image_string))
    assert gif.size == (2 * SIZE, SIZE) and (event.width, event.height) == gif.size
    assert gif.n_frames == 16  # the first validation batch's sample 0 has 16 frames
    # the two panels differ (ground truth vs an untrained reconstruction) and are not blank
    first = np.asarray(gif.convert("RGB"))
    left, right = first[:, :SIZE], first[:, SIZE:]
    assert (left < 250).any() and (right < 250).any() and not np.array_equal(left, right)
    sheet = Image.open(io.BytesIO(images["val/preview_sheet"][0].encoded_image_string))
    assert sheet.format == "PNG"


def test_disabled_or_no_video_logger_renders_nothing(tmp_path, monkeypatch):
    calls = []
    real = previews.render_preview
    monkeypatch.setattr(previews, "render_preview", lambda *a, **k: calls.append(1) or real(*a, **k))
    logger = TensorBoardLogger(tmp_path, name="off", version=0)
    _fit(tmp_path, logger, epochs=1, preview_every_n_val=None)
    assert _images(logger.log_dir) == {} and calls == []
    _fit(tmp_path / "csv", CSVLogger(tmp_path / "csv"), epochs=1)  # default: every validation
    assert calls == []


def test_a_failing_renderer_warns_and_training_goes_on(tmp_path, monkeypatch):
    def broken(*args, **kwargs):
        raise RuntimeError("no pixels today")

    monkeypatch.setattr(previews, "render_preview", broken)
    logger = TensorBoardLogger(tmp_path, name="broken", version=0)
    with pytest.warns(previews.PreviewWarning, match="no pixels today"):
        module = _fit(tmp_path, logger, epochs=2)
    assert module.trainer.global_step == 2 and module.trainer.state.finished


def test_wandb_logger_gets_a_gif_file_and_the_sheet(tmp_path, monkeypatch):
    logger = WandbLogger(offline=True, save_dir=str(tmp_path))
    logged = {}
    monkeypatch.setattr(logger, "log_video", lambda key, videos, step=None, **kw: logged.update(video=(key, videos, step)))
    monkeypatch.setattr(logger, "log_image", lambda key, images, step=None, **kw: logged.update(image=(key, images, step)))
    frames = np.random.default_rng(0).integers(0, 255, (5, 16, 24, 3), dtype=np.uint8)
    assert previews.log_preview([logger, CSVLogger(tmp_path)], "val/preview", frames, 7, 10.0,
                                tmp_path) == ["WandbLogger"]
    key, videos, step = logged["video"]
    assert key == "val/preview" and step == 7
    gif = Image.open(videos[0])
    assert gif.format == "GIF" and gif.n_frames == 5 and str(tmp_path / "previews") in videos[0]
    key, images, step = logged["image"]
    assert key == "val/preview_sheet" and images[0].ndim == 3 and step == 7


def test_preview_schedule_and_frame_choice():
    assert [previews.preview_due(3, i) for i in range(5)] == [True, False, False, True, False]
    assert not any(previews.preview_due(n, 0) for n in (None, 0, -1))
    idx = previews.frame_indices(64, 16)
    assert len(idx) == 16 and idx[0] == 0 and idx[-1] == 63
    assert previews.frame_indices(5, 16).tolist() == [0, 1, 2, 3, 4]
