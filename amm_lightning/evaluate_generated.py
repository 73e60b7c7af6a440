"""``amm-eval --generated NPZ_OR_DIR ...``: the generation metrics of generated animations
(amm_lightning/evaluation/generated.py). amm-eval (amm_lightning/evaluate.py) parses the
arguments, with the flags both evaluations share, and hands them here."""

from __future__ import annotations

import sys
import time

from amm_lightning.evaluation import (GeneratedInputError, evaluate_generated, format_generated_table,
                                      generated_files, usage_error, write_json)


def _check_generated_outputs(args, preview_dir: str | None) -> str | None:
    """--json / --preview: not an input, not inside an input folder, writable; -> refusal or None."""
    from amm_lightning.io.output_paths import OutputPathError, check_outputs_against

    outputs = [("--json", args.json, "file")] if args.json and args.json != "-" else []
    try:
        check_outputs_against(outputs + ([("--preview", preview_dir, "dir")] if preview_dir else []),
                              "--generated", args.generated)
    except OutputPathError as e:
        return str(e)
    return None


def run_generated(args) -> int:
    """amm-eval --generated: generation metrics of npz files (exit 2 on a bad file)."""
    if args.sir_frames is not None and args.sir_frames < 1:
        return usage_error("--sir-frames must be >= 1")
    preview_dir = (args.preview or args.write_glb) if args.preview is not None else None
    if args.preview is not None and not preview_dir:
        return usage_error("--preview needs a folder: --preview OUTDIR (or --write-glb OUTDIR)")
    refused = _check_generated_outputs(args, preview_dir)
    if refused:
        return usage_error(refused)
    t0 = time.perf_counter()
    try:
        files = generated_files(args.generated)
        result = evaluate_generated(files, args.sir_frames, preview_dir, args.num_glb, args.fps,
                                    args.preview_size)
    except GeneratedInputError as e:
        if args.debug:
            raise
        return usage_error(str(e))
    result = {"generated": list(args.generated), "seconds": round(time.perf_counter() - t0, 3),
              **result}
    out = sys.stderr if args.json == "-" else sys.stdout
    if args.per_sample:
        for row in result["samples"]:
            print(" ".join([row["file"]] + [f"{k}={row[k]:.5g}" for k in result["metrics"]]), file=out)
    print(format_generated_table(result), file=out)
    if result["previews"]:
        print(f"{len(result['previews'])} preview files in {preview_dir}", file=out)
    write_json(args.json, result)
    return 0 if result["num_samples"] else 1
