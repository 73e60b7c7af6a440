import warnings

import lightning.pytorch as pl
import pytest
import torch

from amm_lightning.data.curriculum import CurriculumCallback, parse_stages, stage_at, total_steps
from amm_lightning.data.datamodule import MeshDataModule

STAGES = [
    dict(name="16f", train="DM_4096v_16f_train", frames=16, steps=4, batch_size=2),
    dict(name="32f", train="DM_4096v_32f_train", frames=32, steps=3, batch_size=2),
    dict(name="64f", train="DM_4096v_64f_train", frames=64, steps=5, batch_size=2),
]


def test_stage_at_boundaries():
    stages = parse_stages(STAGES)
    assert total_steps(stages) == 12
    expected = [0] * 4 + [1] * 3 + [2] * 5 + [2, 2]
    assert [stage_at(stages, s).index for s in range(14)] == expected
    pos = stage_at(stages, 5)
    assert (pos.start_step, pos.end_step, pos.steps_left(5)) == (4, 7, 2)


def test_stage_validation():
    with pytest.raises(ValueError, match="open-ended"):
        parse_stages([dict(train="x", frames=16, steps=None, batch_size=1), dict(train="y", frames=16, steps=1, batch_size=1)])
    with pytest.raises(ValueError, match="batch_size or max_tokens"):
        parse_stages([dict(train="x", frames=16, steps=3)])
    open_ended = parse_stages([dict(train="x", frames=16, steps=2, batch_size=1), dict(train="y", frames=32, steps=None, batch_size=1)])
    assert stage_at(open_ended, 10**6).index == 1 and total_steps(open_ended) is None


def test_stream_follows_global_step_and_epoch_is_cut_at_boundary(shard_root):
    dm = MeshDataModule(stages=STAGES, data_dir=str(shard_root), epoch_steps=3, num_workers=0)
    dm.setup("fit")
    s = dm.train_stream(global_step=3)  # one step left in stage 0
    assert s.spec.stage_index == 0 and len(s) == 1 and s.spec.frames == 16
    s = dm.train_stream(global_step=5)  # resumed mid stage 1
    assert s.spec.stage_index == 1 and len(s) == 2 and s.spec.frames == 32
    assert "32f" in s.spec.urls[0]
    s = dm.train_stream(global_step=5, accumulate=4)  # batches = steps x accumulation
    assert len(s) == 8
    s = dm.train_stream(global_step=40)  # past the end: last stage continues
    assert s.spec.stage_index == 2 and len(s) == 3


class StepRecorder(pl.LightningModule):
    def __init__(self):
        super().__init__()
        self.w = torch.nn.Parameter(torch.zeros(()))
        self.seen: list[tuple[int, str, int]] = []

    def training_step(self, batch, batch_idx):
        stage = batch["keys"][0].split("_")[2]  # "DM_4096v_32f_train-s00001" -> "32f"
        self.seen.append((self.global_step, stage, int(batch["num_chunks"][0])))
        return (self.w * batch["vertices"].mean()) ** 2 + self.w ** 2

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.1)


def _trainer(tmp_path, max_steps):
    return pl.Trainer(max_steps=max_steps, max_epochs=-1, reload_dataloaders_every_n_epochs=1,
                      use_distributed_sampler=False, logger=False, enable_checkpointing=False,
                      enable_progress_bar=False, enable_model_summary=False, num_sanity_val_steps=0,
                      accelerator="cpu", devices=1, default_root_dir=str(tmp_path),
                      callbacks=[CurriculumCallback()])


def _expected_stage(step):
    return "16f" if step < 4 else ("32f" if step < 7 else "64f")


def test_trainer_switches_stages_and_resumes_mid_stage(shard_root, tmp_path):
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", ".*does not have many workers.*")
        warnings.filterwarnings("ignore", ".*IterableDataset.*__len__.*")
        dm = MeshDataModule(stages=STAGES, data_dir=str(shard_root), epoch_steps=3, num_workers=0)
        model = StepRecorder()
        trainer = _trainer(tmp_path, 12)
        trainer.fit(model, datamodule=dm)
        assert [s for s, _, _ in model.seen] == list(range(12))
        assert [st for _, st, _ in model.seen] == [_expected_stage(s) for s in range(12)]
        assert all(c <= {"16f": 1, "32f": 2, "64f": 4}[st] for _, st, c in model.seen)

        # stop inside stage 1, save, resume in a fresh trainer
        dm = MeshDataModule(stages=STAGES, data_dir=str(shard_root), epoch_steps=3, num_workers=0)
        first = StepRecorder()
        trainer = _trainer(tmp_path, 5)
        trainer.fit(first, datamodule=dm)
        ckpt = tmp_path / "mid.ckpt"
        trainer.save_checkpoint(ckpt)
        dm = MeshDataModule(stages=STAGES, data_dir=str(shard_root), epoch_steps=3, num_workers=0)
        resumed = StepRecorder()
        trainer = _trainer(tmp_path, 12)
        trainer.fit(resumed, datamodule=dm, ckpt_path=str(ckpt))
    steps = [s for s, _, _ in resumed.seen]
    assert steps[0] == 5 and steps[-1] == 11 and steps == sorted(steps)
    assert [st for _, st, _ in resumed.seen] == [_expected_stage(s) for s in steps]
