"""Run configuration: the package's Hydra files match the dataclasses, every field can be
set, and every bad value is refused up front with the key named."""

from __future__ import annotations

import json
import math
from dataclasses import fields
from pathlib import Path

import pytest
import torch
import yaml

from bilevel.rl.config import PPOConfig
from blct.config import SimParams
from blct.experiments.job import compose, run_job
from blct.experiments.run_eval import json_safe, write_json
from blct.run_config import (
    LOWER_CONFIGS,
    PPO_TRAIN_FIELDS,
    ConfigError,
    QPLowerConfig,
    RunConfig,
    lower_defaults,
    resolve_device,
    validate,
)

CONF = Path(__file__).resolve().parent.parent / "configs" / "dqct"
BASE = ["+scenario=left", "train=smoke"]


def test_sim_config_file_is_the_dataclass():
    """sim/default.yaml and the default robot body (robot/go1_box.yaml, at sim.team) are
    together every field of SimParams with its default."""
    sim = yaml.safe_load((CONF / "sim" / "default.yaml").read_text())
    sim["team"].update(yaml.safe_load((CONF / "robot" / "go1_box.yaml").read_text()))
    assert sim == SimParams().to_dict()
    assert compose([*BASE, "locomotion=ideal"])["sim"] == SimParams().to_dict()


@pytest.mark.parametrize("name", sorted(LOWER_CONFIGS))
def test_lower_config_files_are_the_dataclasses(name: str):
    """Each ``lower=<name>`` file holds exactly its schema's fields and defaults."""
    assert yaml.safe_load((CONF / "lower" / f"{name}.yaml").read_text()) == lower_defaults(name)
    assert sorted(p.stem for p in (CONF / "lower").glob("*.yaml")) == sorted(LOWER_CONFIGS)
    validate(compose([*BASE, f"lower={name}"]))


def test_nls_solver_schema_names_real_nls_layer_options():
    """Every ``lower.solver`` default is a keyword of bilevel.NLSLayer (the layer is built
    with them), and any other NLSLayer keyword may be set."""
    import inspect

    from bilevel.nls.theseus_layer import NLSLayer

    params = inspect.signature(NLSLayer.__init__).parameters
    assert set(lower_defaults("nls")["solver"]) <= set(params)
    validate(compose([*BASE, "lower=nls", "+lower.solver.line_search=false"]))


@pytest.mark.parametrize(("overrides", "match"), [
    (["+lower.gradiant=implicit"], r"gradiant.*valid: \['backend', 'gradient'"),
    (["lower.name=qpp"], r"lower\.name='qpp'.*none,qp,nls"),
    (["lower.backend=foo"], r"lower\.backend='foo'.*native"),
    (["lower.gradient=foo"], r"lower\.gradient='foo'.*straight_through"),
    (["lower.projection_coef=-1"], r"projection_coef must be >= 0"),
    (["lower.projection_coef=abc"], r"projection_coef must be a finite number"),
    (["lower=none", "lower.gradient=implicit"], r"lower\.gradient='implicit'.*\['none'\]"),
    (["lower=nls", "lower.backward=adjoint"], r"lower\.backward='adjoint'"),
    (["lower=nls", "lower.alpha=0"], r"alpha must be in \(0, 1\]"),
    (["lower=nls", "+lower.solver.rhoo=3"], r"lower\.solver key.*rhoo.*valid: .*rho"),
])
def test_bad_lower_configs_are_refused_naming_the_key(overrides: list[str], match: str):
    """Before this check ``lower.name=qpp`` trained a QP policy and a misspelt key was
    silently ignored."""
    with pytest.raises(ConfigError, match=match):
        validate(compose([*BASE, *overrides]))


@pytest.mark.parametrize("preset", ["default", "smoke"])
def test_every_ppo_field_is_in_the_train_configs(preset: str):
    train = yaml.safe_load((CONF / "train" / f"{preset}.yaml").read_text())
    assert set(PPO_TRAIN_FIELDS) <= set(train)
    cfg = compose(["+scenario=left", f"train={preset}"])
    made = RunConfig.from_dict(cfg).train.ppo
    for f in fields(PPOConfig):
        if f.name in train:
            assert getattr(made, f.name) == train[f.name], f.name


def test_sim_fields_are_set_without_plus():
    cfg = compose([*BASE, "locomotion=ideal", "sim.tracking_tau=0.2", "sim.reward.progress=5"])
    params = SimParams.from_dict(cfg["sim"])
    assert params.tracking_tau == 0.2 and params.reward.progress == 5
    # the form used before every key existed is no longer rewritten: Hydra refuses it
    from hydra.errors import ConfigCompositionException

    with pytest.raises(ConfigCompositionException, match="tracking_noise"):
        compose([*BASE, "+sim.tracking_noise=0.1"])


def test_plain_tracking_is_asked_for_with_the_ideal_world():
    """The default run trains under the go1 preset; the plain tracking model (lag / noise in
    an otherwise exact world) is ``locomotion=ideal sim.tracking_*``. A command line is
    taken as written: ``sim.tracking_*`` alone asks for both models and is refused."""
    from blct.model.locomotion import preset

    assert SimParams.from_dict(compose(BASE)["sim"]).locomotion == preset("go1")
    cfg = compose([*BASE, "locomotion=ideal", "sim.tracking_noise=0.1"])
    params = SimParams.from_dict(cfg["sim"])
    assert params.tracking_noise == 0.1 and params.locomotion == preset("ideal")
    for both in ([*BASE, "sim.tracking_noise=0.1"],
                 [*BASE, "locomotion=go1", "sim.tracking_tau=0.2"]):
        with pytest.raises(ConfigError, match="locomotion=ideal.*not both"):
            validate(compose(both))


def test_train_fields_once_hidden_from_hydra_are_settable():
    cfg = compose([*BASE, "train.target_kl=0.02", "train.anneal_lr=false", "train.adam_eps=1e-6"])
    made = RunConfig.from_dict(cfg).train.ppo
    assert (made.target_kl, made.anneal_lr, made.adam_eps) == (0.02, False, 1e-6)


@pytest.mark.parametrize("override,key", [
    ("train.total_steps=0", "train.total_steps"),
    ("train.total_steps=-5", "train.total_steps"),
    ("train.num_envs=0", "train.num_envs"),
    ("train.eval_every=0", "train.eval_every"),
    ("train.checkpoint_every=-1", "train.checkpoint_every"),
    ("train.val_instances=0", "train.val_instances"),
    ("train.hidden=[]", "train.hidden"),
    ("train.learning_rate=-1", "train.learning_rate"),
    ("train.num_minibatches=0", "train.num_minibatches"),
    ("train.gamma=1.5", "train.gamma"),
    ("eval.instances=0", "eval.instances"),
    ("eval.instances=-3", "eval.instances"),
    ("eval.instances=1000", "eval.instances"),
    ("scenario.pool_size=0", "scenario.pool_size"),
    ("threads=0", "threads"),
    ("mode=fly", "mode"),
    ("device=tpu", "device"),
    ("device=banana", "device"),
    ("sim.dt=-1", "dt"),
    ("sim.team.vx_max=true", "vx_max"),  # a bool is not a speed (it read as 1.0)
    ("sim.lower.tube=true", "tube"),
    ("sim.payload_rays=true", "payload_rays"),
    ("sim.lower.walls_per_body=true", "walls_per_body"),
    ("scenario.name=[left]", "scenario.name"),  # was a TypeError (unhashable list)
    ("scenario.name=nowhere", "scenario.name"),
    ("lower.name=[qp]", "lower.name"),  # was a TypeError (unhashable list)
    ("+train.nonsense=1", "nonsense"),
    ("+eval.nonsense=1", "nonsense"),
    ("+nonsense=1", "nonsense"),
])
def test_bad_values_are_refused_naming_the_key(override: str, key: str):
    cfg = compose([*BASE, override])
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        validate(cfg)


def test_unknown_train_key_lists_the_valid_ones():
    with pytest.raises(ConfigError, match="total_steps"):
        validate(compose([*BASE, "+train.totl_steps=5"]))


def test_eval_instances_bounds_accept_the_whole_range():
    validate(compose([*BASE, "eval.instances=1"]))
    validate(compose([*BASE, "eval.instances=100"]))
    validate(compose(BASE))  # null: every instance


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_cuda_without_cuda_is_a_clear_error():
    with pytest.raises(ConfigError, match="CUDA is not available"):
        resolve_device("cuda")
    assert resolve_device("cpu") == torch.device("cpu")


def test_missing_scenario_lists_the_choices():
    with pytest.raises(ConfigError, match="left.*right|forward"):
        validate(compose(["train=smoke"]))


def test_json_has_no_nan(tmp_path: Path):
    data = {"a": math.nan, "b": [1.0, math.inf, -math.inf], "c": {"d": 2}}
    write_json(tmp_path / "x.json", data)
    assert json.loads((tmp_path / "x.json").read_text()) == {"a": None, "b": [1.0, None, None],
                                                              "c": {"d": 2}}
    assert json_safe(data)["c"] == {"d": 2}


@pytest.mark.parametrize(("argv", "match"), [
    (["lower.gradiant=implicit"], r"lower has no 'gradiant'; valid: \['backend', 'gradient'"),
    (["lower=nls", "lower.solver.rhoo=1"], r"lower\.solver has no 'rhoo'.*'rho_init'"),
    (["seeed=3"], r"top-level has no 'seeed'.*'seed'"),
    (["sim.team.vx_mx=1"], r"sim\.team has no 'vx_mx'.*'vx_max'"),
])
def test_unknown_command_line_keys_name_the_valid_ones(argv: list[str], match: str):
    from blct.experiments.job import unknown_command_line_keys

    message = unknown_command_line_keys(["+scenario=left", *argv])
    assert message is not None and __import__("re").search(match, message), message


def test_known_command_lines_pass_the_key_check():
    from blct.experiments.job import unknown_command_line_keys

    assert unknown_command_line_keys([
        "+scenario=left", "train=smoke", "lower=nls", "lower.solver.rho=1e6", "seed=0,1",
        "--multirun", "hydra/launcher=basic", "hydra.run.dir=x", "+train.extra=1",
        "locomotion=go1_rough", "sim.locomotion.tau=[0.1,0.1,0.1]", "eval.worlds=[ideal]",
    ]) is None


def test_the_command_refuses_an_unknown_key_before_hydra(tmp_path: Path):
    import subprocess
    import sys

    root = Path(__file__).resolve().parent.parent
    out = subprocess.run([sys.executable, str(root / "examples" / "dqct.py"), "+scenario=left",
                          "lower.gradiant=implicit"], cwd=tmp_path, capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 2, out.stderr
    assert "valid: ['backend', 'gradient', 'name', 'projection_coef']" in out.stderr
    assert not (tmp_path / "runs").exists()


@pytest.mark.parametrize("seed", [-1, 2**63])
def test_a_seed_outside_the_generators_range_is_refused_before_writing(tmp_path: Path,
                                                                        seed: int):
    """Issue 28, row 3: the scenario registry draws training maps from non-negative seeds;
    a seed outside the range is a ConfigError naming it, and no run folder content."""
    args = ["+scenario=left", "train=smoke", f"seed={seed}"]
    with pytest.raises(ConfigError, match=rf"seed must be in \[0, {2**63 - 1}\], got {seed}"):
        run_job(compose(args), tmp_path / "run", args)
    assert not (tmp_path / "run").exists()


def test_the_typed_config_is_built_once_and_gives_back_its_dict():
    """RunConfig.from_dict validates and types a resolved config; to_dict is the same
    plain dict (config.yaml's bytes), and a saved config.yaml reads back the same."""
    plain = compose([*BASE, "seed=5", "lower.projection_coef=0.25", "train.hidden=[16,8]"])
    cfg = RunConfig.from_dict(plain)
    assert isinstance(cfg.lower, QPLowerConfig) and cfg.lower.gradient == "detached"
    assert cfg.train.hidden == (16, 8) and cfg.seed == 5
    # the one PPOConfig of the run: train.* fields, the seed, lower.projection_coef
    assert (cfg.train.ppo.seed, cfg.train.ppo.projection_coef) == (5, 0.25)
    assert cfg.train.ppo.num_steps == plain["train"]["num_steps"]
    assert cfg.sim == SimParams.from_dict(plain["sim"]) and cfg.scenario.name == "left"
    assert cfg.to_dict() == plain and list(cfg.to_dict()) == list(plain)
    text = yaml.safe_dump(cfg.to_dict(), sort_keys=False)
    assert RunConfig.from_dict(yaml.safe_load(text)) == cfg
    with pytest.raises(ConfigError, match=r"train\.hidden"):
        RunConfig.from_dict({**plain, "train": {**plain["train"], "hidden": []}})


def test_the_removed_lag_objective_reads_in_stored_runs_and_is_refused_when_on():
    """sim.lower.lag_objective was removed (measured no gain, docs/robustness.md): a stored
    run's ``false`` still reads, ``true`` names the removal."""
    plain = compose(BASE)
    old = {**plain["sim"], "lower": {**plain["sim"]["lower"], "lag_objective": False}}
    assert SimParams.from_dict(old) == SimParams.from_dict(plain["sim"])
    on = {**plain, "sim": {**old, "lower": {**old["lower"], "lag_objective": True}}}
    with pytest.raises(ConfigError, match=r"sim\.lower\.lag_objective was removed"):
        RunConfig.from_dict(on)
