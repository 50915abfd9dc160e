"""Tests of the hard test split and the subset tags (no planner runs: the A* verification
belongs to ``python -m blct.scenarios.hard``; here the stored record must regenerate)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from shapely import affinity
from shapely.geometry import Point, box
from shapely.ops import unary_union

from blct import scenarios as S
from blct.scenarios import hard
from blct.scenarios._common import START_SIDE_MARGIN
from blct.scenarios.registry import load_hard_set_json, load_hard_solvability_json

TEAM = S.TEAM
SIDE_START = TEAM.side_by_side_width + 2 * START_SIDE_MARGIN


def _key(p: dict) -> str:
    return json.dumps(p, sort_keys=True)


def _poly(b):
    cx, cy, th, hx, hy = (float(v) for v in b)
    p = affinity.rotate(box(-hx, -hy, hx, hy), th, origin=(0, 0), use_radians=True)
    return affinity.translate(p, cx, cy)


@pytest.fixture(scope="module")
def stored():
    return load_hard_set_json(), load_hard_solvability_json()


# ----------------------------------------------------------------------------- API


def test_split_argument():
    for fn in (S.test_set, S.test_set_params):
        with pytest.raises(ValueError) as err:
            fn("left", split="tricky")
        for split in S.SPLITS:
            assert split in str(err.value)
    assert S.SPLITS == ("standard", "hard")
    assert S.test_set("left")[0] is S.test_set("left", split="standard")[0]
    assert S.test_set("left", split="hard")[0] is S.test_set("left", split="hard")[0]
    with pytest.raises(ValueError, match="left"):
        S.test_set("upstairs", split="hard")


@pytest.mark.parametrize("name", S.SCENARIOS)
def test_regime_argument(name):
    with pytest.raises(ValueError) as err:
        S.sample_params(name, np.random.default_rng(0), regime="extreme")
    for regime in S.REGIMES:
        assert regime in str(err.value)
    a = S.sample_params(name, np.random.default_rng(0))
    assert a == S.sample_params(name, np.random.default_rng(0), regime="standard")
    assert a != S.sample_params(name, np.random.default_rng(0), regime="hard")


# ----------------------------------------------------------------------------- stored data


@pytest.mark.parametrize("name", S.SCENARIOS)
def test_stored_hard_split_regenerates_exactly(name, stored):
    sets, _ = stored
    attempts = sets["attempts"][name]
    assert len(attempts) == len(sets["scenarios"][name]) == S.TEST_SET_SIZE
    regenerated = [S.hard_candidate_params(name, i, a) for i, a in enumerate(attempts)]
    assert sets["scenarios"][name] == regenerated
    assert S.test_set_params(name, split="hard") == regenerated
    assert [lay.params for lay in S.test_set(name, split="hard")] == regenerated


@pytest.mark.parametrize("name", S.SCENARIOS)
def test_rejection_record_is_complete(name, stored):
    """Instance i skipped exactly its recorded rejections: candidates 0..attempts[i]-1."""
    sets, tags = stored
    attempts = sets["attempts"][name]
    assert tags["scenarios"][name] == [True] * S.TEST_SET_SIZE
    assert tags["reasons"][name] == ["ok"] * S.TEST_SET_SIZE
    assert tags["config"]["cell"] == 0.05 and tags["config"]["margin"] == 0.02
    rejected: dict[int, list[int]] = {}
    for r in tags["rejected"][name]:
        assert r["reason"] != "ok"
        rejected.setdefault(r["index"], []).append(r["attempt"])
    for i, a in enumerate(attempts):
        assert rejected.get(i, []) == list(range(a)), i
    geometric = [
        S.from_params(p, with_field=False).solvable for p in sets["scenarios"][name]
    ]
    assert tags["geometric"][name] == geometric


@pytest.mark.parametrize("name", S.SCENARIOS)
def test_hard_split_disjoint_from_standard_and_training(name, stored):
    hard_keys = {_key(p) for p in stored[0]["scenarios"][name]}
    assert len(hard_keys) == S.TEST_SET_SIZE
    assert not hard_keys & {_key(p) for p in S.test_set_params(name)}
    assert not hard_keys & {_key(p) for p in S.training_params(name, 1000, seed=0)}
    mixed = S.training_params(name, 1000, seed=0, hard_fraction=1.0)
    assert not hard_keys & {_key(p) for p in mixed}


@pytest.mark.parametrize("name", S.SCENARIOS)
def test_training_pool_hard_fraction(name):
    """A pool's hard share comes from the hard regime on its own stream, after the
    standard instances, which stay those of the plain pool."""
    plain = S.training_params(name, 40, seed=3)
    mixed = S.training_params(name, 40, seed=3, hard_fraction=0.25)
    assert len(mixed) == 40
    assert [_key(p) for p in mixed[:30]] == [_key(p) for p in plain[:30]]
    std_keys = {_key(p) for p in S.training_params(name, 200, seed=3)}
    assert not {_key(p) for p in mixed[30:]} & std_keys
    # the hard regime's widths: no side-by-side-wide neck / second corridor
    if name == "forward":
        assert all(p["w_narrow"] < TEAM.side_by_side_width for p in mixed[30:])
        assert sum(p["w_narrow"] < TEAM.side_by_side_width for p in mixed[:30]) < 30
    else:
        assert all(min(p["w1"], p["w2"]) < 1.02 for p in mixed[30:])  # module docstring
    assert S.training_params(name, 40, seed=3, hard_fraction=0.0) == plain
    with pytest.raises(ValueError, match="hard_fraction"):
        S.training_params(name, 4, hard_fraction=1.5)


# ----------------------------------------------------------------------------- content


@pytest.mark.parametrize("name", S.SCENARIOS)
def test_hard_layouts(name):
    layouts = S.test_set(name, split="hard")
    for lay in layouts:
        assert lay.solvable and lay.solvable_reason == "ok"  # the A*-verified tag
        walls = unary_union([_poly(w) for w in lay.walls])
        assert Point(*lay.goal).distance(walls) >= S.INFLATION
        assert lay.geodesic(lay.start[:2]) < 20.0  # goal reachable in the field
        assert lay.field.shape == S.grid_shape(name)
    counts = S.subset_counts(layouts)
    assert counts["wide"] == 0
    if name == "forward":
        assert counts["reconfigure"] == S.TEST_SET_SIZE
        assert all(lay.widths[1] < TEAM.side_by_side_width for lay in layouts)
    else:
        assert counts["reconfigure"] >= 40 and counts["narrow"] >= 20
        for lay in layouts:
            if S.subset(lay) == "reconfigure":
                assert lay.widths[0] >= SIDE_START and lay.widths[1] <= 0.75
            else:  # both corridors about the corner's single-file limit
                assert max(lay.widths) <= 1.01
    # harder than the standard split: more forced switches than there
    assert counts["reconfigure"] > S.subset_counts(S.test_set_params(name))["reconfigure"]


# ----------------------------------------------------------------------------- subsets


def _turn(w1, w2):
    return {"scenario": "left", "w1": w1, "w2": w2}


def _fwd(ww, wn):
    return {"scenario": "forward", "w_wide": ww, "w_narrow": wn}


def test_subset_rules():
    assert S.SUBSETS == ("wide", "reconfigure", "narrow")
    assert S.subset(_fwd(1.7, 1.55)) == "wide"
    assert S.subset(_fwd(1.7, 1.45)) == "reconfigure"  # pre-check: 1.40 + 2 x 0.05
    assert S.subset(_fwd(1.55, 1.55)) == "narrow"  # too narrow to start side by side
    assert S.subset(_turn(2.0, 2.0)) == "wide"
    assert S.subset(_turn(1.7, 1.7)) == "reconfigure"  # side-by-side corner test fails
    assert S.subset(_turn(1.7, 0.6)) == "reconfigure"
    assert S.subset(_turn(1.5, 2.5)) == "narrow"
    assert S.subset(dict(_turn(1.7, 0.6), scenario="right")) == "reconfigure"
    # the rule follows the team: a slimmer team passes side by side
    slim = S.TeamGeometry(link_length=0.9)
    assert S.subset(_fwd(1.7, 1.45), slim) == "wide"


@pytest.mark.parametrize("split", S.SPLITS)
@pytest.mark.parametrize("name", S.SCENARIOS)
def test_subset_matches_generator_tags(name, split):
    """Subsets agree with the tags the generators stored (start mode, side-by-side)."""
    for p in S.test_set_params(name, split):
        tag = S.subset(p)
        if p["start_mode"] == "single_file":
            assert tag == "narrow"
        else:
            assert tag == ("wide" if p["side_by_side"] else "reconfigure")
    lay = S.from_params(p, with_field=False)
    assert S.subset(lay) == S.subset(p)


def test_standard_subset_counts():
    """Few standard instances force a switch: the reason for the hard split."""
    got = {n: S.subset_counts(S.test_set_params(n)) for n in S.SCENARIOS}
    assert got == {
        "left": {"wide": 51, "reconfigure": 12, "narrow": 37},
        "right": {"wide": 54, "reconfigure": 7, "narrow": 39},
        "forward": {"wide": 44, "reconfigure": 31, "narrow": 25},
    }


# ----------------------------------------------------------------------------- drawing


def test_draw_instance_rejects_until_verified():
    """The rejection loop with a stand-in verifier (no A*): deterministic, records skips."""
    calls = []

    def verify(layout):
        calls.append(layout.params)
        return len(calls) > 2, "ok" if len(calls) > 2 else "no path", 0.5

    row = hard.draw_instance("forward", 7, verify)
    assert row["attempt"] == 2 and row["index"] == 7
    assert [r["attempt"] for r in row["rejected"]] == [0, 1]
    assert row["params"] == S.hard_candidate_params("forward", 7, 2) == calls[2]
    with pytest.raises(RuntimeError, match="no solvable candidate"):
        hard.draw_instance("left", 0, lambda lay: (False, "no path", 0.0), max_attempts=2)


def test_write_hard_split_round_trip(tmp_path):
    drawn = hard.draw_hard_split(["right"], size=2, verify=lambda lay: (True, "ok", 0.1),
                                 log=None)
    sets_path, tags_path = hard.write_hard_split(drawn, {"right": 1.0}, tmp_path)
    sets, tags = json.loads(sets_path.read_text()), json.loads(tags_path.read_text())
    assert sets["scenarios"]["right"] == [S.hard_candidate_params("right", i, 0) for i in (0, 1)]
    assert sets["attempts"] == {"right": [0, 0]}
    assert tags["scenarios"] == {"right": [True, True]} and tags["rejected"] == {"right": []}
    # a second scenario merges in without touching the first
    more = hard.draw_hard_split(["left"], size=1, verify=lambda lay: (True, "ok", 0.1), log=None)
    hard.write_hard_split(more, None, tmp_path)
    sets2 = json.loads(sets_path.read_text())
    assert list(sets2["scenarios"]) == ["left", "right"]
    assert sets2["scenarios"]["right"] == sets["scenarios"]["right"]
