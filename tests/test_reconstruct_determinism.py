"""``reconstruct`` repeats itself to the byte, so the cache keys of the stages after it hold."""

from __future__ import annotations

from test_cli import ppacap

from conftest import EXAMPLE


def test_reconstruct_of_the_example_flight_is_the_same_bytes_in_fresh_processes(tmp_path):
    outputs = []
    for attempt in range(2):
        output = tmp_path / f"recon{attempt}.mcap"
        result = ppacap("reconstruct", str(EXAMPLE), "-o", str(output), "--cache-dir", str(tmp_path / f"cache{attempt}"))
        assert result.returncode == 0, result.stderr
        assert " ran: " in result.stdout  # computed each time, not restored from a cache
        outputs.append(output.read_bytes())
    assert outputs[0] == outputs[1]
