"""The one error type of bundle handling."""


class BundleError(ValueError):
    """A bundle (or a checkpoint given to export) that is refused; the message is one line."""

    def __init__(self, message: str):
        super().__init__(" ".join(str(message).split()))


class WrongNetworkError(BundleError):
    """A bundle of another network than the one asked for (``net_class``: what it holds)."""

    def __init__(self, message: str, net_class: str):
        super().__init__(message)
        self.net_class = net_class
