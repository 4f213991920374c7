"""Recordings on disk: the MCAP container writer and reader with damage recovery, and file summaries (docs/artifacts.md)."""
