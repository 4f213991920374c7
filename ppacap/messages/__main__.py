"""Regenerate schemas/: ``python -m ppacap.messages [DIR]``."""

import sys

from ppacap.messages import write_schema_files

for path in write_schema_files(sys.argv[1] if len(sys.argv) > 1 else "schemas"):
    print(path)
