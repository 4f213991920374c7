"""The live system: the per-frame loop, the safety module and the flight of `ppacap fly` (docs/live.md)."""
