"""The two evaluations amm-eval runs, as library functions: ``evaluate`` (a VAE bundle's
reconstructions of a shard split) and ``evaluate_generated`` (generation metrics of generated
animations). The commands are amm_lightning/evaluate.py and amm_lightning/evaluate_generated.py."""

from amm_lightning.evaluation.common import safe_name, usage_error, write_json
from amm_lightning.evaluation.generated import (GeneratedInputError, evaluate_generated, format_generated_table,
                                                generated_files, load_generated, write_generated_preview)
from amm_lightning.evaluation.reconstruction import (DEFAULT_FRAMES, batch_metrics, build_test_loader, evaluate,
                                                     format_table, reconstruct, sample_arrays, shard_source,
                                                     write_sample_glbs, write_sample_preview)

__all__ = ["evaluate", "evaluate_generated", "shard_source", "build_test_loader", "reconstruct", "batch_metrics",
           "sample_arrays", "write_sample_glbs", "write_sample_preview", "format_table", "DEFAULT_FRAMES",
           "GeneratedInputError", "generated_files", "load_generated", "write_generated_preview",
           "format_generated_table", "safe_name", "usage_error", "write_json"]
