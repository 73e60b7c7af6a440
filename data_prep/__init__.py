"""Raw animated meshes -> WebDataset shards (see data_prep/schema.py for the format).

    from data_prep import prepare, read_any
    summary = prepare(["raw/"], "data/shards", jobs=4)

Names are imported lazily so that `import data_prep.schema` (the datamodule's
import) stays light.
"""

_EXPORTS = {
    "prepare": "data_prep.pipeline",
    "PrepConfig": "data_prep.process",
    "read_any": "data_prep.readers",
    "AnimatedMesh": "data_prep.types",
    "ReadError": "data_prep.types",
}

__all__ = list(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        import importlib

        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'data_prep' has no attribute {name!r}")
