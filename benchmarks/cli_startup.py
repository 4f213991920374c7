"""Start-up time of the command line: ``--help`` of ppacap and of its commands, and ``ppacap fly``'s first frame.

Prints one JSON object per figure: {"bench": NAME, "value": V, "unit": U}, each the median of
--repeats runs of a fresh process (``python -m ppacap``, as the ``ppacap`` script runs): its wall
time and its CPU time (user + system), which a busy machine inflates less.
The baseline, measured in the same run, is ``python -c pass``: the interpreter's own start, which
no command can avoid. Each command runs once unmeasured first, so the operating system's file
cache and Python's bytecode caches are warm, as they are for an installed package. The fly figure
is the time from starting ``ppacap fly`` to its first frame's progress line (stderr being no
terminal, the command prints one at the first frame), with the simulator and the anny cache warm
(and the CPU time the process had used by then, from /proc on Linux),
and beside it the parts of the start-up that the command itself reports (``start-up 6.1 s (...)``).
The last line is the load average during the run: the machine may be shared.

    python benchmarks/cli_startup.py [--repeats 7] [--fly-repeats 3]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HELPS = {
    "ppacap_help": ["--help"],
    "ppacap_fly_help": ["fly", "--help"],
    "ppacap_eval_flights_help": ["eval", "flights", "--help"],
    "ppacap_detect_help": ["detect", "--help"],
    "ppacap_reconstruct_help": ["reconstruct", "--help"],
}
"""Figures and the ppacap arguments they time."""


def _environment() -> dict[str, str]:
    """This environment, but writing bytecode caches (an installed package has them)."""
    environment = dict(os.environ)
    environment.pop("PYTHONDONTWRITEBYTECODE", None)
    return environment


def _children_cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def timed_s(command: list[str], *, repeats: int) -> tuple[float, float]:
    """Median wall and CPU time of ``command`` (after one unmeasured run); it must exit 0."""
    wall, cpu = [], []
    for index in range(repeats + 1):
        start, start_cpu = time.perf_counter(), _children_cpu_s()
        subprocess.run(command, check=True, stdout=subprocess.DEVNULL, env=_environment())
        if index > 0:
            wall.append(time.perf_counter() - start)
            cpu.append(_children_cpu_s() - start_cpu)
    return statistics.median(wall), statistics.median(cpu)


def _cpu_s(pid: int) -> float:
    """CPU time (user + system, all threads) a running process has used so far; NaN without /proc."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return math.nan
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def first_frame_s(out: Path) -> dict[str, float]:
    """Seconds from starting a 3 s simulated flight to its first frame's progress line, and the
    start-up parts the command reports (``fly_startup_<part>_s``)."""
    command = [sys.executable, "-m", "ppacap", "fly", "--duration", "3", "-o", str(out)]
    start = time.perf_counter()
    with subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=_environment()) as process:
        assert process.stderr is not None
        seen, seen_cpu, parts = None, math.nan, {}
        for line in process.stderr:
            if seen is None and line.startswith("flying:"):
                seen, seen_cpu = time.perf_counter() - start, _cpu_s(process.pid)
            if reported := re.match(r"start-up ([\d.]+) s \((.*)\)", line):
                parts = {"fly_startup_s": float(reported[1])}
                for part in reported[2].split(", "):  # "live loop 1.5 s"
                    name, value, _ = part.rsplit(" ", 2)
                    parts[f"fly_startup_{name.replace(' ', '_')}_s"] = float(value)
    if process.returncode != 0 or seen is None:
        raise RuntimeError(f"ppacap fly failed (exit {process.returncode}) or printed no progress")
    return {"fly_first_frame_s": seen, "fly_first_frame_cpu_s": seen_cpu, **parts}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--fly-repeats", type=int, default=3, help="0 leaves the fly figure out")
    args = parser.parse_args()
    commands = {"python_pass": [sys.executable, "-c", "pass"]}
    commands.update({name: [sys.executable, "-m", "ppacap", *arguments] for name, arguments in HELPS.items()})
    figures = {}
    for name, command in commands.items():
        figures[f"{name}_s"], figures[f"{name}_cpu_s"] = timed_s(command, repeats=args.repeats)
    if args.fly_repeats > 0:
        with tempfile.TemporaryDirectory() as directory:
            out = Path(directory) / "flight.mcap"
            first_frame_s(out)  # warm: the anny cache, numba's kernels, the body preview
            runs = [first_frame_s(out) for _ in range(args.fly_repeats)]
            figures.update({name: statistics.median(run[name] for run in runs) for name in runs[0]})
    for name, value in figures.items():
        print(json.dumps({"bench": name, "value": round(value, 3), "unit": "s"}))
    print(json.dumps({"bench": "load_average_1min", "value": os.getloadavg()[0], "unit": "processes"}))


if __name__ == "__main__":
    main()
