"""The Dask backend: the same units on a LocalCluster of two worker processes give a local run's result."""

import pytest
from conftest import FAST, FAST_ARGS, pairs_of

from weakrect.preprocess import PreprocessConfig, preprocess

distributed = pytest.importorskip("dask.distributed", reason="the optional extra weakrect[dask] is not installed")


def test_dask_backend_equals_local_run(small_synthetic, tmp_path):
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None
    ) as cluster:
        manifest = preprocess(
            small_synthetic["dir"],
            tmp_path / "dask",
            PreprocessConfig.from_dict(FAST),
            backend="dask",
            scheduler=cluster.scheduler_address,
        )
    local = preprocess(small_synthetic["dir"], tmp_path / "local", PreprocessConfig.from_dict(FAST), jobs=1)
    assert manifest["num_pairs"] == local["num_pairs"] > 0
    assert manifest["shards"] == local["shards"]
    assert pairs_of(tmp_path / "dask") == pairs_of(tmp_path / "local")


def test_a_scheduler_address_that_cannot_be_used_is_one_clear_error(small_synthetic, tmp_path):
    from click.testing import CliRunner

    from weakrect.cli import main

    r = CliRunner().invoke(
        main,
        ["preprocess", str(small_synthetic["dir"]), str(tmp_path / "ds"), "--backend", "dask"]
        + ["--scheduler", "garbage", *FAST_ARGS],
    )
    assert r.exit_code == 2 and "cannot connect to the scheduler 'garbage'" in r.output, r.output
    assert "Traceback" not in r.output
