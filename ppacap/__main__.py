"""``python -m ppacap``: the same as the ``ppacap`` command."""

from ppacap.cli import main

main()
