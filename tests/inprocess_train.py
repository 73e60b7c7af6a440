"""amm-train's main() in the test process: one import of torch and Lightning for many short
runs and error cases (test modules that use it import amm_lightning.train at their top, since
Lightning's log handlers bind stderr at import)."""
from __future__ import annotations

import logging
import sys

import amm_lightning.train as train_mod


def run_main(monkeypatch, *argv: str) -> int:
    """main() with these arguments and no user HYDRA_FULL_ERROR; returns the exit status."""
    from hydra.core.global_hydra import GlobalHydra

    monkeypatch.setenv("HYDRA_FULL_ERROR", "")
    monkeypatch.setenv(train_mod._USER_FULL_ERROR, "")
    monkeypatch.setattr(train_mod, "_traceback_requested", False)
    monkeypatch.setattr(sys, "argv", ["amm-train", *argv])
    handlers, level = list(logging.root.handlers), logging.root.level
    GlobalHydra.instance().clear()
    try:
        train_mod.main()
    except SystemExit as e:
        return int(e.code or 0)
    finally:
        GlobalHydra.instance().clear()
        for h in [h for h in logging.root.handlers if h not in handlers]:  # Hydra's job logging
            logging.root.removeHandler(h)
            h.close()
        logging.root.setLevel(level)
    return 0
