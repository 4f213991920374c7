"""Viewing recordings in Rerun: ppacap's messages as Rerun entities (``scene``) and the viewer they go to (``view``)."""
