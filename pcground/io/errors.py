"""I/O error types."""


class FormatError(ValueError):
    """A file is malformed, truncated or of the wrong size; the message names the file."""
