"""glibc mmap-threshold setting used by train.py's malloc_mmap_threshold_mb."""

import ctypes.util
import sys

import pytest

from amm_lightning.utils.cpu_memory import set_mmap_threshold


def test_off_by_default_and_bounds():
    assert set_mmap_threshold(None) is False
    for bad in (0, -1, 64):
        with pytest.raises(ValueError, match="mmap threshold"):
            set_mmap_threshold(bad)


@pytest.mark.skipif(not sys.platform.startswith("linux") or ctypes.util.find_library("c") is None,
                    reason="glibc only")
def test_applies_on_glibc():
    assert set_mmap_threshold(32) is True  # glibc's default maximum: harmless for the suite


def test_train_config_has_the_key(repo_root):
    from omegaconf import OmegaConf

    cfg = OmegaConf.load(repo_root / "conf" / "train.yaml")
    assert "malloc_mmap_threshold_mb" in cfg and cfg.malloc_mmap_threshold_mb is None
