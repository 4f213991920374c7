"""Recordings on disk: the MCAP container writer and reader with damage recovery, the message layer
(ppacap's pydantic messages as JSON payloads), and file summaries (docs/artifacts.md)."""

from ppacap.errors import PpacapError


class ArtifactError(PpacapError):
    """A file that cannot be read as a ppacap artifact, or a message that does not decode."""
