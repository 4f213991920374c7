"""--scheduler takes a Dask address of the form tcp://HOST:PORT or tls://HOST:PORT, and nothing else."""

from __future__ import annotations

import pytest
from test_cli import assert_clean_error, run

from ppacap.evaluation.experiments import PlannersParams, check_scheduler_address

BAD = ["foo", "127.0.0.1:8786", "http://127.0.0.1:8786", "tcp://127.0.0.1", "tcp://127.0.0.1:notaport", "tcp://127.0.0.1:0",
       "tcp://127.0.0.1:70000", "tcp://host name:8786", "inproc://127.0.0.1/1/2"]  # fmt: skip


@pytest.mark.parametrize("address", ["tcp://127.0.0.1:8786", "tls://scheduler.example.org:8786", "tcp://[::1]:8786"])
def test_dask_addresses_are_accepted(address):
    assert check_scheduler_address(address) == address
    assert PlannersParams(scheduler=address).scheduler == address


@pytest.mark.parametrize("address", BAD)
def test_other_addresses_are_one_line_errors(tmp_path, address):
    result = run("eval", "planners", "--views", "1", "--preset", "quick", "--scheduler", address, "--out", str(tmp_path))
    assert_clean_error(result, "is not tcp://HOST:PORT or tls://HOST:PORT")
    assert not list(tmp_path.iterdir())
    with pytest.raises(ValueError, match="is not tcp://HOST:PORT"):
        PlannersParams(scheduler=address)


def test_the_help_says_the_cluster_must_be_trusted():
    help_text = " ".join(run("eval", "planners", "--help").stdout.split())
    assert "must be a trusted cluster" in help_text and "unpickles" in help_text
