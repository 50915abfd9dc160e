"""The study scripts in ``bench/`` whose records live in ``results/``: each imports, its
command line parses to the results folder it writes, and where a committed record can be
rebuilt from committed data alone, the script rebuilds it byte for byte (results/README.md
names the command of each)."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "bench"
RESULTS = ROOT / "results"

#: script -> the results folder its records go to by default
STUDIES = {
    "exec_time": "results/robustness/exec_time",
    "exec_time_where": "results/robustness/exec_time",
    "go1_walking_sensitivity": "results/robustness/go1_walking",
    "walking_commands": "results/physics/walking",
}


def load(name: str) -> ModuleType:
    """Import ``bench/<name>.py`` as a module (its folder on sys.path, as when it is run:
    ``exec_time_where`` imports its sibling ``exec_time``)."""
    if str(BENCH) not in sys.path:
        sys.path.insert(0, str(BENCH))
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, BENCH / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("name", sorted(STUDIES))
def test_study_writes_into_its_results_folder_by_default(name):
    module = load(name)
    args = module.parser().parse_args([])
    assert args.out == STUDIES[name] and (ROOT / args.out).is_dir()
    assert module.parser().parse_args(["--out", "elsewhere"]).out == "elsewhere"


def test_footprint_and_agreement_read_the_walking_records_by_default():
    fp = load("go1_walking_footprint").parser().parse_args([])
    assert fp.out == "results/robustness/go1_walking/footprint.json"
    ag = load("go1_walking_agreement").parser().parse_args([])
    for path in (fp.walking, ag.walking, ag.folder, ag.walking_before):
        assert (ROOT / path).is_dir(), path
    assert ag.out is None  # agreement.md|json go beside the sweep they read


def test_exec_time_markdown_rebuilds_from_its_json():
    module = load("exec_time")
    folder = RESULTS / "robustness" / "exec_time"
    rec = json.loads((folder / "exec_time.json").read_text())
    text = module.markdown(rec["results"], rec["training_seeds"])
    assert text == (folder / "exec_time.md").read_text()


def test_where_markdown_rebuilds_from_its_json():
    module = load("exec_time_where")
    folder = RESULTS / "robustness" / "exec_time"
    rec = json.loads((folder / "where.json").read_text())
    for by_label in rec["lost_and_qp"].values():
        for row in by_label.values():  # JSON made the fractions' float keys strings
            row["lost_s"] = {float(k): v for k, v in row["lost_s"].items()}
    text = module.markdown(rec["lost_and_qp"], rec["projection_coef"])
    assert text == (folder / "where.md").read_text()


def test_seed_cells_median_and_mean():
    cells = load("exec_time").seed_cells(
        [{"loss": 0.1, "hard_go1_success": 0.9}, {"loss": 0.05, "hard_go1_success": 1.0},
         {"loss": 0.2, "hard_go1_success": 0.95}])
    assert cells == {"loss": "+10.0 / +5.0 / +20.0 %", "median": "+10.0 %",
                     "mean": "+11.7 %", "hard": "90.0 / 100.0 / 95.0", "hard_mean": "95.0"}


def test_agreement_counts_caught_confirmed_and_same_verdict():
    compare = load("go1_walking_agreement").compare
    kin_ok = np.array([[True, False, True, False], [True, True, True, False]])
    walk = np.array(["success", "collision", "fall", "success"])
    c = compare(kin_ok, walk)
    # walking fails instances 1, 2: kinematically failed in 1 of those 4 (instance, seed) pairs;
    # same verdict: 2 of 4 pairs at seed 0, 1 of 4 at seed 1
    assert c["caught"] == pytest.approx(1 / 4)
    # kinematic failures: (0,1), (0,3), (1,3); walking fails only instance 1 of them
    assert c["confirmed"] == pytest.approx(1 / 3)
    assert c["agree"] == pytest.approx(3 / 8) and c["walking_fail_instances"] == 2
    assert c["walking_collisions_caught"] == pytest.approx(1 / 2)


def test_agreement_runs_on_the_committed_records(tmp_path):
    module = load("go1_walking_agreement")
    module.main(["--out", str(tmp_path)])
    table = json.loads((tmp_path / "agreement.json").read_text())
    assert {sc: sorted(table[sc]) for sc in table} == {
        sc: ["astar", "blct", "rl", "rrtstar"] for sc in ("left", "forward", "right")}
    assert "footprint" in table["left"]["blct"]  # footprint.json is committed beside it
    rows = [line for line in (tmp_path / "agreement.md").read_text().splitlines()
            if line.startswith("| left |")]
    assert len(rows) == 4 + 3  # four methods, and the three the footprint check covers


def test_walking_commands_features_and_table():
    module = load("walking_commands")
    limit = np.array([[0.8, 0.4, 1.0], [0.0, 0.0, 0.0]])
    still = np.zeros((2, 3))
    trace = [{"command": limit}, {"command": still}]
    f = module.episode_features(trace, max_tilt=0.3)
    assert f["vy_at_limit"] == pytest.approx(0.25) and f["omega_at_limit"] == pytest.approx(0.25)
    assert f["max_domega"] == pytest.approx(1.0) and f["mean_domega"] == pytest.approx(0.5)
    rows = [{"index": 0, "outcome": "success", **f}, {"index": 1, "outcome": "fall", **f}]
    text = module.markdown({"left": {"BLCT": rows}})
    assert "| left | BLCT | fall | 1 | 25 % | 25 % | 0.500 | 1.00 | 0.30 |" in text
