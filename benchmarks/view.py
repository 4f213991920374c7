"""Time to ready of ``ppacap view``: a flight and its reconstruction logged into Rerun and the .rrd
written (``--save``), or the web viewer serving (``--web``), beside reading the same files.

Prints one JSON object per figure: {"bench": NAME, "value": V, "unit": U}, each the median of
--repeats fresh ``python -m ppacap view`` processes: the wall time from the process start to
its line saying the .rrd is written or the viewer serves (what a user waits), and the ready
time the command reports itself (from its inputs checked to ready). The baseline, measured in
the same run, is a fresh process reading and decoding every message of the same files with
ppacap's reader (what any viewer of ppacap's JSON recordings has to do). The last line is the
load average during the run: the machine may be shared.

    ppacap fly --duration 30 -o flight30.mcap && ppacap reconstruct flight30.mcap -o recon30.mcap
    python benchmarks/view.py flight30.mcap recon30.mcap [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

_READ_ALL = (
    "import sys\nfrom ppacap.artifacts.container import open_readers, merged\n"
    "print(sum(1 for raw in merged(open_readers(sys.argv[1:])) if raw.decode() is not None))"
)


def _view(files: list[str], mode: str) -> tuple[float, float]:
    """Wall seconds to the ready line of one fresh ``ppacap view`` process, and the ready time it reports."""
    with tempfile.TemporaryDirectory() as folder:
        extra = ["--save", str(Path(folder) / "view.rrd")] if mode == "save" else ["--web"]
        start = time.perf_counter()
        process = subprocess.Popen(
            [sys.executable, "-m", "ppacap", "view", *files, *extra], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True
        )
        assert process.stdout is not None
        line = process.stdout.readline()
        wall_s = time.perf_counter() - start
        if mode == "web":
            process.terminate()  # the web viewer serves until stopped
        process.wait(timeout=60)
    found = re.search(r"ready in ([0-9.]+) s", line)
    if found is None:
        raise SystemExit(f"ppacap view printed {line!r}, not its ready line")
    return wall_s, float(found.group(1))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("files", nargs="+", help="A flight and its reconstruction.")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    files = [str(Path(f).resolve()) for f in args.files]
    size_mb = sum(Path(f).stat().st_size for f in files) / 1e6
    figures: dict[str, list[float]] = {}
    _view(files, "save")  # warm the file cache and bytecode, as for an installed package
    for _ in range(args.repeats):
        start = time.perf_counter()
        subprocess.run([sys.executable, "-c", _READ_ALL, *files], check=True, capture_output=True)
        figures.setdefault("baseline_read_and_decode_wall_s", []).append(time.perf_counter() - start)
        for mode in ("save", "web"):
            wall_s, ready_s = _view(files, mode)
            figures.setdefault(f"view_{mode}_wall_s", []).append(wall_s)
            figures.setdefault(f"view_{mode}_reported_ready_s", []).append(ready_s)
    print(json.dumps({"bench": "input_mb", "value": round(size_mb, 1), "unit": "MB"}))
    for name, values in figures.items():
        print(json.dumps({"bench": name, "value": round(statistics.median(values), 2), "unit": "s"}))
    print(json.dumps({"bench": "load_average_1min", "value": os.getloadavg()[0], "unit": "processes"}))


if __name__ == "__main__":
    main()
