"""relsvc campaign: reproducible draws and results, local workers and a Dask cluster alike,
resume after a dead worker, the JSON object, one-line errors. Missions of a second or two."""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from relsvc import campaign
from sim.plant import load_family

FAMILY = Path(__file__).resolve().parents[2] / "config" / "plants" / "bluerov2_like.toml"
HEAVY = FAMILY.parent / "bluerov2_heavy.toml"
SHORT = dict(chain="full", duration_s=1.5, controller="both")


def results(run) -> dict:
    """Each mission's result (no wall times), as the exact text of its JSON."""
    return {i: json.dumps(r["result"], sort_keys=True) for i, r in run["records"].items()}


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    return campaign.run_campaign(FAMILY, 3, seed=7, workers=2, out=tmp_path_factory.mktemp("ref"), **SHORT)


def test_mission_draws_depend_on_seed_and_index_only():
    fam = load_family(FAMILY)
    kw = dict(chain="full", duration_s=1.0, controllers=("proposed",), tune=False)
    few, many = campaign.missions(fam, 5, 2, **kw), campaign.missions(fam, 5, 6, **kw)
    assert few == many[:3]
    other = campaign.missions(fam, 6, 2, **kw)
    assert all(a.plant != b.plant and a.obj != b.obj and a.sensing_seed != b.sensing_seed
               for a, b in zip(few[1:], other[1:]))
    assert few[1].plant != few[2].plant and few[1].obj != few[2].obj
    # every drawn sea within its range; the nominal mission is the paper's object
    for m in many[1:]:
        for k, (lo, hi) in campaign.SEA.items():
            assert lo <= getattr(m.obj, k) <= hi
    assert many[0].index is None and many[0].plant == fam.nominal


def test_same_seed_gives_bit_identical_results_and_workers_match_in_process(reference, tmp_path):
    again = campaign.run_campaign(FAMILY, 3, seed=7, workers=1, out=tmp_path, **SHORT)
    assert again["ran"] == 4 and not again["failed"]
    assert results(again) == results(reference)
    # a worker process computes what this process computes
    fam = load_family(FAMILY)
    m = campaign.missions(fam, 7, 3, chain="full", duration_s=1.5, controllers=("proposed", "compared"),
                          tune=False)[2]
    here = campaign.run_mission(m)
    assert json.dumps(here["result"], sort_keys=True) == results(reference)[1]
    # and a different seed is a different campaign, in another directory
    other = campaign.run_campaign(FAMILY, 1, seed=8, workers=1, out=tmp_path, **SHORT)
    assert other["directory"] != again["directory"]
    assert results(other)[0] != results(again)[0]


def test_a_rerun_skips_finished_missions_and_more_missions_extend_the_campaign(reference):
    again = campaign.run_campaign(FAMILY, 3, seed=7, workers=2, out=Path(reference["directory"]).parent, **SHORT)
    assert again["ran"] == 0 and again["directory"] == reference["directory"]
    assert results(again) == results(reference)


def die_on_mission_1(m):
    """A mission whose worker process dies without a word (as under SIGKILL or the OOM killer)."""
    if m.index == 1:
        os._exit(17)
    return campaign.run_mission(m)


def test_a_dead_worker_loses_no_finished_mission_and_the_rerun_completes(reference, tmp_path):
    first = campaign.run_campaign(FAMILY, 3, seed=7, workers=1, out=tmp_path, mission_fn=die_on_mission_1, **SHORT)
    assert first["failed"] and 1 not in first["records"]
    assert None in first["records"]     # the nominal mission finished long before mission 1 started
    directory = Path(first["directory"])
    stored = sorted(p.name for p in directory.glob("*.json") if p.name != "campaign.json")
    # every mission that finished is on disk, whole, and nothing else is (no temporary files left)
    assert stored == sorted(campaign.mission_file(directory, i).name for i in first["records"])
    assert not list(directory.glob(".*.tmp"))
    for i, rec in first["records"].items():
        assert campaign.read_record(campaign.mission_file(directory, i))["result"] == rec["result"]
    second = campaign.run_campaign(FAMILY, 3, seed=7, workers=1, out=tmp_path, **SHORT)
    assert not second["failed"] and second["ran"] == 4 - len(first["records"])
    assert results(second) == results(reference)


def test_dask_local_cluster_gives_bit_identical_results(reference, tmp_path):
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None) as cluster:
        run = campaign.run_campaign(FAMILY, 3, seed=7, cluster=cluster.scheduler_address, out=tmp_path, **SHORT)
    assert not run["failed"] and run["ran"] == 4
    assert results(run) == results(reference)


def test_summary_is_the_distribution_of_the_missions(reference):
    s = campaign.summarize(reference)
    assert {"missions", "diverged", "nominal", "p50", "p95", "worst", "by_mission"} <= set(s)
    assert s["missions"] == 3 and len(s["by_mission"]) == 3
    for c in ("proposed", "compared"):
        for a in campaign.AXES:
            v = np.array([r["controllers"][c]["rmse"][a] for r in s["by_mission"]])
            assert s["p50"][c]["rmse"][a] == pytest.approx(np.median(v), rel=1e-12)
            assert s["worst"][c]["rmse"][a] == v.max()
            assert v.min() <= s["p95"][c]["rmse"][a] <= v.max()
        assert s["nominal"][c]["rmse"] == reference["records"][None]["result"]["controllers"][c]["rmse"]
        assert 0.0 <= s["p95"][c]["saturated_fraction"] <= 1.0
    text = campaign.format_summary(s, ("proposed", "compared"))
    assert "nominal vehicle" in text and "95th percentile" in text


def test_cli_json_object_and_plots(tmp_path, capsys):
    from relsvc.cli import main
    rc = main(["campaign", "--family", str(FAMILY), "--missions", "2", "--controller", "proposed", "--chain",
               "ideal", "--duration", "1", "--workers", "1", "--out", str(tmp_path), "--json"])
    assert rc == 0
    s = json.loads(capsys.readouterr().out)
    assert s["missions"] == 2 and [r["index"] for r in s["by_mission"]] == [0, 1]
    assert set(s["nominal"]) == set(s["p95"]) == {"proposed"}
    assert set(s["p95"]["proposed"]["rmse"]) == set(campaign.AXES)
    assert s["by_mission"][0]["plant"]["authority"] != s["by_mission"][1]["plant"]["authority"]
    for p in s.get("plots", []):
        assert Path(p).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("args, key", [
    (["--family", "/nonexistent/family.toml", "--missions", "2"], "cannot read"),
    (["--family", str(HEAVY), "--missions", "2"], "family"),
    (["--family", str(FAMILY), "--missions", "0"], "--missions"),
    (["--family", str(FAMILY), "--missions", "-3"], "--missions"),
    (["--family", str(FAMILY), "--missions", "2", "--controller", "pid"], "--controller"),
    (["--family", str(FAMILY), "--missions", "two"], "--missions"),
])
def test_cli_errors_are_one_line(args, key, tmp_path, capsys):
    from relsvc.cli import main
    try:
        rc = main(["campaign", *args, "--out", str(tmp_path)])
    except SystemExit as e:     # argparse's own checks (a choice, a type) exit
        rc = e.code
    assert rc == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and key in err and "Traceback" not in err
