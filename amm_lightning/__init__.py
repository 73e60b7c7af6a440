__version__ = "0.1.0"

__all__ = ["Animator", "Animation"]


def __getattr__(name: str):
    # lazy: `import amm_lightning` stays cheap (no torch) for the CLIs that do not sample
    if name in ("Animator", "Animation"):
        from amm_lightning import animator

        return getattr(animator, name)
    raise AttributeError(f"module 'amm_lightning' has no attribute {name!r}")
