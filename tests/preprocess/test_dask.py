"""The Dask backend: the same units on a LocalCluster of two worker processes give a local run's result."""

import pytest
from conftest import FAST, pairs_of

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
