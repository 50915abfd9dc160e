"""``examples/compare.py`` says what it will train and evaluate before it starts, writes into
a new folder by default, and writes into one that holds files (the committed
``results/compare`` among them) only when told to. The comparison itself is replaced by a
stand-in here: what is checked is the command's own behaviour."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.cli_modules import compare_cli


@pytest.fixture
def cli(monkeypatch, tmp_path):
    """``examples/compare.py`` as a module, run from an empty working directory, with
    :func:`blct.experiments.compare.run_comparison` recording its calls."""
    mod = compare_cli()
    calls: list[dict] = []

    def run_comparison(scenario_names, methods, checkpoints, out, **kwargs):
        calls.append({"scenarios": list(scenario_names), "methods": list(methods),
                      "out": str(out), **kwargs})
        Path(out).mkdir(parents=True, exist_ok=True)
        (Path(out) / "table1.md").write_text("| table |\n")
        return {"wall_time_s": 0.0}

    monkeypatch.setattr(mod.compare, "run_comparison", run_comparison)
    monkeypatch.chdir(tmp_path)
    mod.calls = calls
    return mod


def test_the_plan_is_said_before_anything_runs(cli, capsys):
    assert cli.main(["--no-gifs"]) == 0
    out = capsys.readouterr().out
    first = out.splitlines()[0]
    # no checkpoint here: the six learned runs are trained first, and it says so
    # with the default command's budget: the checkpoints a table evaluates are the ones
    # `python examples/dqct.py +scenario=<s>` trains (they were trained at 200k while the
    # default was 800k)
    assert first.startswith("training 6 missing checkpoint(s) first") and "800,000 steps" in first
    for m in ("rl", "blct"):
        for s in ("left", "forward", "right"):
            assert f"{m}/{s} into runs/compare/{s}-" in first
    assert "evaluating astar, rrtstar, rl, blct on left, forward, right: 100 test" in out
    assert out.index("evaluating") < out.index("| table |")  # said before the table


def test_no_train_with_a_missing_checkpoint_is_refused_up_front(cli, capsys):
    assert cli.main(["--methods", "blct", "--scenarios", "left", "--no-train"]) == 2
    assert "no checkpoint for blct/left" in capsys.readouterr().err
    assert cli.calls == [] and not Path("runs").exists()
    ckpt = Path("mine.pt")
    ckpt.write_bytes(b"x")
    assert cli.main(["--methods", "blct", "--scenarios", "left", "--no-train",
                     "--checkpoints", f"blct.left={ckpt}"]) == 0
    assert "training" not in capsys.readouterr().out


def test_default_output_is_a_new_folder_and_overwriting_needs_asking(cli, capsys):
    args = ["--methods", "astar", "--scenarios", "left", "--instances", "1"]
    assert cli.main(args) == 0
    first = Path(cli.calls[-1]["out"])
    assert first.parent == Path("runs/compare") and (first / "table1.md").is_file()
    assert not Path("results").exists()  # nothing committed is touched by default
    # a folder that holds files is refused, named, and left as it was
    committed = Path("results/compare")
    committed.mkdir(parents=True)
    (committed / "table1.md").write_text("committed\n")
    assert cli.main([*args, "--out", str(committed)]) == 2
    assert "results/compare already holds files; pass --overwrite" in capsys.readouterr().err
    assert (committed / "table1.md").read_text() == "committed\n"
    # --overwrite writes into it, and is what makes results/compare the default
    assert cli.main([*args, "--overwrite"]) == 0
    assert cli.calls[-1]["out"] == "results/compare"
    assert (committed / "table1.md").read_text() == "| table |\n"


def test_a_missing_checkpoint_is_trained_as_the_default_command_trains():
    from blct.experiments.checkpoints import default_train_steps, train_overrides
    from blct.experiments.job import compose

    assert default_train_steps() == compose(["+scenario=left"])["train"]["total_steps"]
    for method in ("rl", "blct"):
        overrides = train_overrides(method, "forward")
        assert not any(o.startswith("train.total_steps") for o in overrides)
        assert compose(overrides)["train"] == compose(["+scenario=forward"])["train"]
    assert "train.total_steps=5000" in train_overrides("rl", "left", 5000)


def test_the_physics_tables_find_the_checkpoints_the_kinematic_table_trained(tmp_path,
                                                                             monkeypatch):
    """A MuJoCo Table I takes a learned method's checkpoint where ``examples/compare.py``
    trains a missing one (``runs/compare/<s>-<mode>``), and refuses a missing one by name
    before any episode runs (it was a traceback from the walking table)."""
    from blct.physics.table import resolve_runs

    monkeypatch.chdir(tmp_path)
    with pytest.raises(FileNotFoundError, match="blct on left: checkpoint"):
        resolve_runs(["astar", "blct"], ["left"], "standard", None)
    trained = tmp_path / "runs/compare/left-detached/checkpoints/best.pt"
    trained.parent.mkdir(parents=True)
    trained.write_bytes(b"x")
    _, ckpts = resolve_runs(["astar", "blct"], ["left"], "standard", None)
    assert Path(ckpts["blct"]["left"]).resolve() == trained
    given = tmp_path / "mine.pt"
    given.write_bytes(b"x")
    _, ckpts = resolve_runs(["blct"], ["left"], "standard", {"blct": {"left": str(given)}})
    assert ckpts["blct"]["left"] == str(given)
