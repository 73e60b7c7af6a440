"""amm-train ends a user error with one line on stderr and exit status 2 (no Hydra
traceback): a data stream that cannot make a batch (StreamError), an unknown override, a
constructor that refuses a config value; debug_traceback=true shows the traceback."""

from __future__ import annotations

import pytest

import amm_lightning.train  # noqa: F401  imported here: lightning's log handlers bind stderr at import
from inprocess_train import run_main  # tests/ (on sys.path through tests/conftest.py)
from reliability_helpers import run_train


def _last_error_line(out) -> str:
    lines = [line for line in out.stderr.splitlines() if line.strip()]
    assert lines, out.log[-3000:]
    return lines[-1]


def test_all_filtered_stream_is_one_line_exit_2(repo_root, tiny_data_root, tmp_path):
    out = run_train(repo_root, tiny_data_root, tmp_path / "run", "data.max_vertices=3", "trainer.max_steps=5",
                    timeout=120)
    assert out.returncode == 2, out.log[-4000:]
    last = _last_error_line(out)
    assert last.startswith("amm-train: error: training stream") and "max_vertices=3" in last, last
    assert "Traceback" not in out.stderr and "Original Traceback" not in last


def _main_in_process(monkeypatch, tmp_path, *overrides: str) -> int:
    """amm-train's main() in this process (composition and instantiation errors come before
    any training, so no subprocess is needed); returns the exit status."""
    return run_main(monkeypatch, "+experiment=vae_tiny", f"hydra.run.dir={tmp_path / 'run'}",
                    f"paths.data_dir={tmp_path / 'no-data'}", *overrides)


@pytest.mark.parametrize("override,words", [("model.no_such_key=1", "model.no_such_key"),
                                            ("model.rec_loss=l7", "rec_loss must be one of")])
def test_config_errors_are_one_line_exit_2(monkeypatch, tmp_path, capsys, override, words):
    assert _main_in_process(monkeypatch, tmp_path, override) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert err and err[-1].startswith("amm-train: error: ") and words in err[-1], err
    assert not any("Traceback" in line for line in err), err


def test_debug_traceback_shows_the_traceback(monkeypatch, tmp_path):
    with pytest.raises(Exception, match="no_such_key"):  # re-raised: Python prints the traceback
        _main_in_process(monkeypatch, tmp_path, "model.no_such_key=1", "debug_traceback=true")
    with pytest.raises(Exception, match="rec_loss"):  # from the composed config's debug_traceback
        _main_in_process(monkeypatch, tmp_path, "model.rec_loss=l7", "debug_traceback=true")


def test_one_line_of_a_dataloader_worker_error():
    from amm_lightning.data.pipeline import StreamError
    from amm_lightning.train import one_line

    wrapped = StreamError("Caught StreamError in DataLoader worker process 0.\nOriginal Traceback (most recent "
                          "call last):\n  File \"x.py\", line 1, in f\n    raise StreamError(m)\n"
                          "amm_lightning.data.pipeline.StreamError: no usable sample: 3 filtered\n")
    assert one_line(wrapped) == "no usable sample: 3 filtered"
    assert one_line(StreamError("two\n  lines")) == "two lines"
