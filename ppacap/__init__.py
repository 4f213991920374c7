"""ppacap: drone-based capture of a moving person (Jiang & Isler, PPA view planning)."""

__version__ = "0.1.0"
