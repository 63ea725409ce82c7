"""The one exception type for errors a user can cause (bad config, missing data, bad log)."""


class UavfusionError(Exception):
    """A user-facing error: the CLI prints its message as one line and exits non-zero."""
