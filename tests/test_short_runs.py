"""Short runs show something (issue 22): a run that ends inside an epoch validates after its
last step, debug=overfit validates every 100 steps (not every 2), debug=fast_dev_run writes
no checkpoint, and TensorBoard gets the hyperparameters with the final metrics (HParams tab)."""
from __future__ import annotations

import csv
from pathlib import Path

import amm_lightning.train  # noqa: F401  imported here: lightning's log handlers bind stderr at import
from inprocess_train import run_main
from test_own_data import small_shards  # noqa: F401  (fixture: two sample files -> shards)

TINY = ["+experiment=vae_tiny", "data.batch_size=2", "trainer.limit_val_batches=1",
        "callbacks.latent_stats.max_batches=1"]


def _val_steps(run: Path) -> list[int]:
    with open(run / "csv" / "metrics.csv") as f:
        return [int(r["step"]) for r in csv.DictReader(f) if r.get("val/loss")]


def test_fast_dev_run_writes_no_checkpoint(monkeypatch, tmp_path, small_shards):
    run = tmp_path / "fdr"
    assert run_main(monkeypatch, *TINY, f"data.data_dir={small_shards}", "debug=fast_dev_run",
                    f"hydra.run.dir={run}") == 0
    assert (run / "config_resolved.yaml").is_file()  # it did run
    assert not list(run.rglob("*.ckpt")), list(run.rglob("*.ckpt"))


def test_overfit_validates_after_the_last_step_not_every_epoch(monkeypatch, tmp_path, small_shards):
    # overfit_batches=2 makes 2-step epochs: epoch-based validation ran at steps 2 and 4
    run = tmp_path / "overfit"
    assert run_main(monkeypatch, *TINY, f"data.data_dir={small_shards}", "debug=overfit", "trainer.max_steps=4",
                    "logger=csv", f"hydra.run.dir={run}") == 0
    assert len(_val_steps(run)) == 1, _val_steps(run)


def test_short_run_validates_and_tensorboard_gets_hparams_with_metrics(monkeypatch, tmp_path, small_shards):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    from tensorboard.plugins.hparams import plugin_data_pb2

    run = tmp_path / "tb"  # 3 steps, epochs of 50: only the final validation can log val/*
    assert run_main(monkeypatch, *TINY, f"data.data_dir={small_shards}", "trainer.max_steps=3", "logger=many",
                    f"hydra.run.dir={run}") == 0
    assert _val_steps(run), "no validation in a run shorter than an epoch"
    events = EventAccumulator(str(run / "tensorboard"))
    events.Reload()
    content = events.PluginTagToContent("hparams")
    experiment = plugin_data_pb2.HParamsPluginData.FromString(content["_hparams_/experiment"]).experiment
    metrics = {m.name.tag for m in experiment.metric_infos}
    assert "hp/val/ave" in metrics, metrics
    hparams = {h.name for h in experiment.hparam_infos}
    assert "model/optimizer/lr" in hparams and "trainer/max_steps" in hparams, sorted(hparams)[:20]
    assert "hp/val/ave" in events.Tags()["scalars"]
