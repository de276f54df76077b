"""Errors raised by the bundle codec."""


class BundleError(ValueError):
    """A .nbvh file that cannot be used. ``code`` names the failure for programs; the message says, for people,
    exactly which part of the file is wrong."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code
