"""Tuning of the advances by scanning: search, resume, and a Dask cluster."""

import json

import pytest

from afmsim import experiments as ex
from afmsim.scan import ScanConfig
from afmsim.tune import tune

CFG = ScanConfig(size_m=2e-6, lines=2, pixels=16, speed_m_s=21e-6)  # crosses both edges


@pytest.fixture(scope="module")
def design():
    from afmsim import Plant

    return ex.design_for_stage(Plant())


def test_search_saves_results_as_they_come_and_resumes(design, tmp_path):
    path = tmp_path / "tune.jsonl"
    seen = []
    best, res = tune(design, CFG, nq_range=(6, 7), nb_range=(3, 4), start=(7, 4),
                     results=path, workers=2, progress=seen.append)
    assert len(seen) == len(res) >= 3
    assert best == min(res, key=lambda p: res[p].cse)
    lines = path.read_text().splitlines()
    assert json.loads(lines[0])["config"]["scan"]["size_m"] == CFG.size_m
    assert len(lines) == 1 + len(res)
    # a second run finds every scan it needs in the file and runs none
    again = []
    best2, res2 = tune(design, CFG, nq_range=(6, 7), nb_range=(3, 4), start=(7, 4),
                       results=path, workers=2, progress=again.append)
    assert again == [] and best2 == best and res2 == res


def test_results_of_another_configuration_are_refused(design, tmp_path):
    path = tmp_path / "tune.jsonl"
    path.write_text(json.dumps({"config": {"scan": {"size_m": 1.0}}}) + "\n")
    with pytest.raises(ValueError, match="another scan configuration"):
        tune(design, CFG, nq_range=(7, 7), nb_range=(4, 4), results=path, workers=1)


def test_grid_on_a_local_dask_cluster_matches_local_processes(design):
    distributed = pytest.importorskip("dask.distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        best_d, res_d = tune(design, CFG, nq_range=(6, 7), nb_range=(4, 4), grid=True,
                             scheduler=cluster.scheduler_address)
    best_l, res_l = tune(design, CFG, nq_range=(6, 7), nb_range=(4, 4), grid=True, workers=2)
    assert res_d == res_l and best_d == best_l
