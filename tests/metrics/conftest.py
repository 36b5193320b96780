"""Fixtures of the metric tests: the DDP ``all_reduce`` cases of the test modules, on 2 gloo processes."""

from __future__ import annotations

import pytest

from tests.helpers.gloo import on_two_ranks

ALL_REDUCE_CASES = {  # fixture key: the case (a module's function of the rank, run under the process group)
    "ssc": "tests.metrics.test_metrics_ssc:all_reduce_case",
    "visibility": "tests.metrics.test_metrics_visibility:all_reduce_case",
}


@pytest.fixture(scope="session")
def all_reduce_on_two_ranks(tmp_path_factory) -> dict[str, list]:
    """{key of ALL_REDUCE_CASES: [rank 0's result, rank 1's]}, every case in ONE spawn of the 2 processes."""
    results = on_two_ranks(ALL_REDUCE_CASES.values(), tmp_path_factory.mktemp("gloo"))
    return {key: results[case] for key, case in ALL_REDUCE_CASES.items()}
