"""Studies on dask.distributed: a LocalCluster of two worker processes gives the same
scores as the sequential run, and a worker killed mid-task leaves no half file while a
rerun finishes only what is missing."""

import json
import logging
import time

import numpy as np
import pytest

from _synthetic_fields import FakeStages, keep_only_what_git_keeps_of_noisy_runs
from pinn import recipes
from pipeline import stages, studies
from pipeline.cli import build_parser, main

distributed = pytest.importorskip("dask.distributed")
TINY = ["--scene", "pipe_tiny"]


@pytest.fixture
def forked_workers(monkeypatch):
    """Worker processes forked from this one, so that the fake CFD stage and the short
    test budgets registered here hold there too; one torch thread everywhere, so that
    both runs do the same arithmetic."""
    import dask

    fakes = FakeStages()
    monkeypatch.setattr(stages, "run_cfd", fakes.run_cfd)
    monkeypatch.setattr(stages, "cfd_is_up_to_date", fakes.cfd_is_up_to_date)
    monkeypatch.setenv("GRANULAR_PINN_THREADS", "1")
    monkeypatch.setitem(recipes.BUDGETS, "test", recipes.Budget(
        "test", "fast", iterations=12, checkpoint_every=6, monitor_seconds=1e9, log_every=6))
    monkeypatch.setitem(recipes.BUDGETS, "slow_test", recipes.Budget(
        "slow_test", "fast", iterations=1500, checkpoint_every=20, monitor_seconds=1e9, log_every=20))
    # A child forked while a thread here writes a log record to a stream inherits that
    # stream's lock held and waits on it forever at its own first record ("Start worker
    # at" into pytest's log-file handler, seen hanging a CI run for 15 min under load).
    # With records below ERROR dropped everywhere, neither this process nor its children
    # write any (a logger's own level, which dask's nanny sets in each child, cannot
    # undo it).
    disabled = logging.root.manager.disable
    logging.disable(logging.WARNING)
    try:
        with dask.config.set({"distributed.worker.multiprocessing-method": "fork"}):
            yield
    finally:
        logging.disable(disabled)


def _scores(root):
    return {path.parent.name: json.loads(path.read_text())["full_field"]
            for path in sorted((root / "pipe_tiny").glob("*/scores.json"))}


def test_a_local_cluster_gives_the_sequential_scores(tmp_path, forked_workers, capsys):
    common = ["study", "sparsity", *TINY, "--budget", "test", "--noise", "0,0.05"]
    assert main([*common, "--out", str(tmp_path / "here")]) == 0
    assert main([*common, "--out", str(tmp_path / "cluster"), "--workers", "2"]) == 0
    out = capsys.readouterr().out
    assert "dashboard http" in out and out.count("study     done") == 2 * 10  # here, then on the cluster
    here, cluster = _scores(tmp_path / "here"), _scores(tmp_path / "cluster")
    assert set(here) == {f"{p}{suffix}" for p in ("heights8", "heights6", "heights4", "heights2", "random640")
                         for suffix in ("", "_noise0.05")}
    assert here == cluster
    csv_path = tmp_path / "cluster" / "studies" / "sparsity_pipe_tiny.csv"
    rows = csv_path.read_text().splitlines()
    assert rows[0].startswith("strategy,points,noise,seed,region") and len(rows) == 1 + 2 * 10
    # each row carries the key its training recorded, which is the key the case trains with now
    args = build_parser().parse_args([*common, "--out", str(tmp_path / "cluster")])
    for row in rows[1:]:
        probes, _, noise, seed, *_, key = row.split(",")
        member = stages.case_from_args(args).with_probes(probes).with_variant(int(seed), float(noise))
        assert key == stages.trained_key(member) == stages.training_key(member, "test", "cpu", int(seed))
    # a clone keeps of the noisy runs only probes.nc and run.json: the rerun trains none of them
    noisy = keep_only_what_git_keeps_of_noisy_runs(tmp_path / "cluster" / "pipe_tiny")
    before = csv_path.read_text()
    assert main([*common, "--out", str(tmp_path / "cluster"), "--workers", "2"]) == 0
    assert "(5 of 10 cases read from its CSV)" in capsys.readouterr().out
    assert csv_path.read_text() == before and not any((run / "model.h5").exists() for run in noisy)


def test_on_a_cluster_the_cases_up_to_date_are_done_before_the_rest_is_submitted(tmp_path, forked_workers,
                                                                                    capsys):
    common = ["study", "sparsity", *TINY, "--budget", "test", "--out", str(tmp_path / "r"), "--workers", "2"]
    assert main(common) == 0
    capsys.readouterr()
    assert main([*common, "--seeds", "2"]) == 0
    done = [line.split()[2] for line in capsys.readouterr().out.splitlines() if line.startswith("study     done")]
    assert len(done) == 10 and set(done[:5]) == {"heights8", "heights6", "heights4", "heights2", "random640"}
    assert all(name.endswith("_seed1") for name in done[5:])


def test_a_worker_killed_mid_task_leaves_no_half_file_and_the_rerun_finishes_it(tmp_path, forked_workers):
    args = build_parser().parse_args(["study", "sparsity", *TINY, "--budget", "slow_test",
                                      "--out", str(tmp_path)])
    case = stages.case_from_args(args)
    stages.stage_reference(case, progress=False)
    run_dir = case.with_probes("heights8").run_dir
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                                  dashboard_address=":0") as cluster, distributed.Client(cluster) as client:
        future = client.submit(studies.run_one, args, "heights8", pure=False)
        deadline = time.monotonic() + 120
        while not (run_dir / "model.h5").is_file():
            assert time.monotonic() < deadline and not future.done(), "no checkpoint appeared"
            time.sleep(0.2)
        client.restart()  # kills the worker process mid-training
        assert not future.done() or future.status != "finished"
    # no half file under any output's name: the checkpoint that exists opens whole;
    # a temporary the killed writer left behind is removed by the next write of it
    assert not (run_dir / "reconstruction.nc").exists()
    import h5py

    with h5py.File(run_dir / "model.h5", "r") as handle:
        assert "state" in handle
    probes_written = (run_dir / "probes.nc").stat().st_mtime_ns
    assert studies.run_one(args, "heights8") == "heights8"
    assert (run_dir / "probes.nc").stat().st_mtime_ns == probes_written  # only what was missing ran
    assert [p for p in tmp_path.rglob("*") if p.name.endswith(".tmp")] == []
    scores = json.loads((run_dir / "scores.json").read_text())
    assert scores["iterations"] == 1500
    assert all(np.isfinite(v) for v in scores["full_field"].values() if v is not None)


def test_local_cluster_workers_start_without_dasks_malloc_trim_threshold(monkeypatch):
    """dask's nanny gives every worker MALLOC_TRIM_THRESHOLD_=65536, under which glibc
    maps every tensor of a training step afresh (1.8x slower here); the study's own
    LocalCluster starts its workers without it, leaving dask's other settings alone."""
    import argparse
    import os

    monkeypatch.delenv(studies.MALLOC_TRIM, raising=False)
    client, cluster = studies.cluster_client(argparse.Namespace(workers=2, scheduler=None))
    try:
        seen = client.run(lambda: (os.environ.get(studies.MALLOC_TRIM), os.environ.get("OMP_NUM_THREADS")))
    finally:
        client.close()
        cluster.close()
    assert len(seen) == 2 and set(seen.values()) == {(None, "1")}
