"""SGTT periodic sampling logs its first animation as a preview (VAE decoding | generated)
to TensorBoard (modules/previews.py); preview_size=null turns it off."""

from __future__ import annotations

import functools
import io
import itertools

import lightning.pytorch as pl
import torch
from lightning.pytorch.loggers import TensorBoardLogger
from PIL import Image

from conftest import mesh_batches

SIZE = 32


def _validate(bundle, batches, tmp_path, **kw):
    from amm_lightning.models.sgtt import SGTT
    from amm_lightning.modules.sgtt_module import SGTTLitModule

    torch.manual_seed(0)
    module = SGTTLitModule(SGTT.from_preset("tiny"), functools.partial(torch.optim.AdamW, lr=1e-3),
                           vae_bundle=str(bundle), sample_num=1, sample_steps=2, ema_decay=None, **kw)
    logger = TensorBoardLogger(tmp_path, name="tb", version=0)
    trainer = pl.Trainer(default_root_dir=tmp_path, accelerator="cpu", devices=1, logger=logger,
                         enable_progress_bar=False, enable_model_summary=False)
    loader = torch.utils.data.DataLoader(batches, batch_size=None, collate_fn=lambda b: b)
    trainer.validate(module, dataloaders=loader)
    from tensorboard.backend.event_processing.event_accumulator import IMAGES, EventAccumulator

    acc = EventAccumulator(logger.log_dir, size_guidance={IMAGES: 0})
    acc.Reload()
    return {tag: acc.Images(tag) for tag in acc.Tags()[IMAGES]}


def test_sampling_validation_logs_a_generated_preview(gen_data_root, tiny_vae_bundle, tmp_path):
    batches = list(itertools.islice(mesh_batches(gen_data_root / "demo", "DM_4096v_16f_val", batch_size=2), 1))
    images = _validate(tiny_vae_bundle, batches, tmp_path / "on", preview_size=SIZE)
    assert set(images) == {"val/preview_generated", "val/preview_generated_sheet"}
    (event,) = images["val/preview_generated"]
    gif = Image.open(io.BytesIO(event.encoded_image_string))
    assert gif.format == "GIF" and gif.size == (2 * SIZE, SIZE)
    assert gif.n_frames == int(batches[0]["frame_mask"][0].sum())
    assert _validate(tiny_vae_bundle, batches, tmp_path / "off", preview_size=None) == {}
