"""The one error type of bundle handling."""


class BundleError(ValueError):
    """A bundle (or a checkpoint given to export) that is refused; the message is one line."""

    def __init__(self, message: str):
        super().__init__(" ".join(str(message).split()))
