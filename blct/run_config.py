"""Validation of a run's configuration, and the configuration a resumed run continues with.

Every value a user can type reaches :func:`validate` before any work starts, so a bad
budget, an unknown key or an unavailable device stops the command at once with the field
named and the valid choices listed, instead of training a random policy or failing deep
inside torch. :func:`resume_config` decides what a resumed run uses: the run's own stored
configuration, changed only where the user explicitly asks for a change that is safe to
make mid-run (budget, threads, evaluation) or insists (``resume_force=true``).
:class:`RunConfig` is the typed form every job function takes, built once by
:meth:`RunConfig.from_dict` after :func:`validate`.

Why one module of about 450 lines: the schema (the ``lower`` group's dataclasses, the
valid keys), its validation and the typed config built from it are one definition of
what a run config is; split, each part would import the others' constants.
"""

from __future__ import annotations

import copy
import inspect
import math
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass, field, fields
from typing import Any

import torch

from bilevel.rl.config import PPOConfig
from blct import scenarios
from blct.config import SimParams
from blct.lower.modes import LOWER_GRADIENTS


class ConfigError(ValueError):
    """A configuration value that cannot be used (the message names the key)."""


#: ``train.*`` keys that are not :class:`PPOConfig` fields.
TRAIN_KEYS = ("total_steps", "num_envs", "hidden", "init_log_std", "eval_every",
              "val_instances", "checkpoint_every")
#: ``train.*`` keys that are :class:`PPOConfig` fields (its other two, ``seed`` and
#: ``projection_coef``, are the run's ``seed`` and ``lower.projection_coef``: see
#: :meth:`RunConfig.from_dict`, the one place a run's PPOConfig is built)
PPO_TRAIN_FIELDS = tuple(f.name for f in fields(PPOConfig)
                         if f.name not in ("seed", "projection_coef"))
EVAL_KEYS = ("enabled", "gif", "instances", "worlds", "splits", "noise_seeds")
TOP_KEYS = ("mode", "checkpoint", "resume", "resume_force", "seed", "device", "threads",
            "sim", "eval", "lower", "train", "scenario", "eval_use_checkpoint_config")
#: seeds the run can use: the scenario registry draws training maps from non-negative
#: seeds (:func:`blct.scenarios.training_params`) and torch's generators take 64 bits
SEED_RANGE = (0, 2**63 - 1)
#: What a resumed run may change without ``resume_force=true``: the budget (to train
#: longer), the machine it runs on, and how it is evaluated. Anything else (scenario,
#: lower level, hyperparameters, seed) would make the run a different experiment.
#: Hydra config groups. Selecting one again on resume (``+scenario=left``, ``train=smoke``)
#: is checked by its ``name`` only: a group's other values are its defaults, which the run
#: may have overridden (``scenario.pool_size=4``) without the user repeating it.
CONFIG_GROUPS = ("scenario", "lower", "train", "sim")
RESUME_MAY_CHANGE = ("resume", "resume_force", "mode", "checkpoint", "threads", "device",
                     "eval", "train.total_steps", "eval_use_checkpoint_config")


# ---------------------------------------------------------------------- lower group


@dataclass(frozen=True)
class NoLowerConfig:
    """``lower=none`` (configs/dqct/lower/none.yaml): the plain-RL baseline, no projection."""

    name: str = "none"
    gradient: str = "none"
    backend: str = "native"
    projection_coef: float = 0.0


@dataclass(frozen=True)
class QPLowerConfig:
    """``lower=qp`` (configs/dqct/lower/qp.yaml): the QP projection through bilevel.QPLayer."""

    name: str = "qp"
    gradient: str = "detached"
    backend: str = "native"
    #: without it the policy asks for commands ≈ 1 m/s outside the
    #: limits at every decision and the QP picks the boundary point (action aliasing);
    #: with it BLCT walks better in the MuJoCo walking world (docs/robustness.md)
    projection_coef: float = 0.1


@dataclass(frozen=True)
class NLSSolverConfig:
    """``lower.solver`` of ``lower=nls``: keyword options of :class:`bilevel.NLSLayer`."""

    optimizer: str = "gauss_newton"
    rho: float = 1.0e8
    rho_init: float = 1.0e2
    rho_growth: float = 1.0e2
    multiplier_updates: int = 0
    max_iterations: int = 20
    truncated_steps: int = 3


@dataclass(frozen=True)
class NLSLowerConfig:
    """``lower=nls`` (configs/dqct/lower/nls.yaml): nonlinear least squares through theseus."""

    name: str = "nls"
    gradient: str = "detached"
    backward: str = "implicit"
    backend: str = "theseus"
    alpha: float = 1.0
    projection_coef: float = 0.0
    #: :class:`bilevel.NLSLayer` keyword options (:class:`NLSSolverConfig`'s by default;
    #: ``lower.solver.*`` may set any other NLSLayer keyword too)
    solver: Mapping[str, Any] = field(default_factory=lambda: asdict(NLSSolverConfig()))


#: each ``lower`` group option's schema; its yaml file holds exactly ``asdict(schema())``
#: (tests/test_run_config.py checks the files against these dataclasses)
LOWER_CONFIGS: dict[str, type] = {"none": NoLowerConfig, "qp": QPLowerConfig,
                                  "nls": NLSLowerConfig}
#: choices of the ``lower`` keys that take one of a fixed set of values
LOWER_CHOICES: dict[str, dict[str, tuple[str, ...]]] = {
    "none": {"gradient": ("none",), "backend": ("native",)},
    "qp": {"gradient": LOWER_GRADIENTS, "backend": ("native", "cvxpylayers")},
    "nls": {"gradient": LOWER_GRADIENTS, "backward": ("implicit", "unrolled", "truncated"),
            "backend": ("theseus",)},
}


def lower_defaults(name: str) -> dict[str, Any]:
    """The ``lower=<name>`` group file's content, from its dataclass."""
    return asdict(LOWER_CONFIGS[name]())


def _nls_solver_options() -> tuple[str, ...]:
    """Every keyword :class:`bilevel.NLSLayer` accepts (``lower.solver.*`` may set any)."""
    from bilevel.nls.theseus_layer import NLSLayer

    return tuple(name for name, p in inspect.signature(NLSLayer.__init__).parameters.items()
                 if name not in ("self", "gradient") and p.kind in (p.KEYWORD_ONLY,
                                                                    p.POSITIONAL_OR_KEYWORD))


def validate_lower(lower: Mapping[str, Any]) -> None:
    """Raise :class:`ConfigError` for an unknown ``lower`` option, key or value."""
    name = lower.get("name")
    if not isinstance(name, str) or name not in LOWER_CONFIGS:
        raise ConfigError(f"lower.name={name!r} is not a lower level; choose "
                          f"lower={{{','.join(LOWER_CONFIGS)}}}")
    schema = LOWER_CONFIGS[name]
    _unknown(lower, [f.name for f in fields(schema)], f"lower (lower={name})")
    for key, choices in LOWER_CHOICES[name].items():
        if key in lower and lower[key] not in choices:
            raise ConfigError(f"lower.{key}={lower[key]!r} is not valid for lower={name}; "
                              f"choose one of {list(choices)}")
    for key in ("projection_coef", "alpha"):
        if key in lower:
            v = lower[key]
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise ConfigError(f"lower.{key} must be a finite number, got {v!r}")
            if v < 0 or (key == "alpha" and not 0 < v <= 1):
                bound = "in (0, 1]" if key == "alpha" else ">= 0"
                raise ConfigError(f"lower.{key} must be {bound}, got {v!r}")
    if name == "nls":
        solver = lower.get("solver") or {}
        if not isinstance(solver, Mapping):
            raise ConfigError(f"lower.solver must be a mapping of NLSLayer options, "
                              f"got {solver!r}")
        _unknown(solver, _nls_solver_options(), "lower.solver")


def _int(value: Any, key: str, low: int = 1, high: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(f"{key} must be an integer, got {value!r}")
    if value < low or (high is not None and value > high):
        bound = f"in [{low}, {high}]" if high is not None else f">= {low}"
        raise ConfigError(f"{key} must be {bound}, got {value}")
    return value


def _unknown(section: Mapping[str, Any], valid: Iterable[str], where: str) -> None:
    valid = tuple(valid)
    bad = sorted(set(section) - set(valid))
    if bad:
        raise ConfigError(f"unknown {where} key(s) {bad}; valid: {sorted(valid)}")


def resolve_device(name: Any) -> torch.device:
    """``torch.device`` for ``device=...``: ``cpu`` or an available ``cuda[:N]``."""
    try:
        dev = torch.device(str(name))
    except (RuntimeError, ValueError) as exc:
        raise ConfigError(f"device={name!r} is not a device; choose cpu or cuda[:N]") from exc
    if dev.type == "cpu":
        return dev
    if dev.type != "cuda":
        raise ConfigError(f"device={name!r} is not supported; choose cpu or cuda[:N]")
    if not torch.cuda.is_available():
        raise ConfigError(
            f"device={name!r} but CUDA is not available (torch {torch.__version__}, "
            f"built with CUDA {torch.version.cuda}); use device=cpu"
        )
    if dev.index is not None and dev.index >= torch.cuda.device_count():
        raise ConfigError(f"device={name!r} but only {torch.cuda.device_count()} CUDA "
                          "device(s) exist")
    return dev


def validate(cfg: Mapping[str, Any]) -> None:
    """Raise :class:`ConfigError` naming the first bad key of a resolved run config."""
    _unknown(cfg, TOP_KEYS, "top-level")
    if "scenario" not in cfg or not cfg["scenario"]:
        raise ConfigError(f"choose a scenario: +scenario={{{','.join(scenarios.SCENARIOS)}}}")
    scen = cfg["scenario"]
    if not isinstance(scen, Mapping):
        raise ConfigError(f"scenario must be a scenario group (+scenario=<name>), got {scen!r}")
    name = scen.get("name")
    if not isinstance(name, str) or name not in scenarios.SCENARIOS:
        raise ConfigError(f"scenario.name={name!r} is not a scenario; valid: "
                          f"{', '.join(scenarios.SCENARIOS)} (+scenario=<name>)")
    _unknown(scen, ("name", "pool_size", "hard_fraction"), "scenario")
    _int(scen.get("pool_size", 1), "scenario.pool_size")
    frac = scen.get("hard_fraction", 0.0)
    if (isinstance(frac, bool) or not isinstance(frac, (int, float))
            or not 0.0 <= float(frac) <= 1.0):
        raise ConfigError(f"scenario.hard_fraction must be a number in [0, 1], got {frac!r}")
    if cfg.get("mode", "train") not in ("train", "eval"):
        raise ConfigError(f"mode must be 'train' or 'eval', got {cfg.get('mode')!r}")
    _int(cfg.get("seed", 0), "seed", *SEED_RANGE)
    _int(cfg.get("threads", 1), "threads")
    resolve_device(cfg.get("device", "cpu"))
    for key in ("resume_force", "eval_use_checkpoint_config"):
        if not isinstance(cfg.get(key, False), bool):
            raise ConfigError(f"{key} must be true or false, got {cfg[key]!r}")

    validate_lower(dict(cfg.get("lower") or {}))

    train = dict(cfg["train"])
    _unknown(train, TRAIN_KEYS + PPO_TRAIN_FIELDS, "train")
    for key in ("total_steps", "num_envs", "eval_every", "val_instances", "checkpoint_every"):
        _int(train.get(key), f"train.{key}")
    hidden = train.get("hidden")
    if not isinstance(hidden, list | tuple) or not hidden or not all(
        isinstance(h, int) and not isinstance(h, bool) and h > 0 for h in hidden
    ):
        raise ConfigError(f"train.hidden must be a non-empty list of positive integers, "
                          f"got {hidden!r}")
    ls = train.get("init_log_std")
    if isinstance(ls, bool) or not isinstance(ls, int | float) or not math.isfinite(ls):
        raise ConfigError(f"train.init_log_std must be a finite number, got {ls!r}")
    _ppo_config(train, cfg)

    ev = dict(cfg.get("eval") or {})
    _unknown(ev, EVAL_KEYS, "eval")
    for key in ("enabled", "gif"):
        if key in ev and not isinstance(ev[key], bool):
            raise ConfigError(f"eval.{key} must be true or false, got {ev[key]!r}")
    if ev.get("instances") is not None:
        n = len(scenarios.test_set(scen["name"]))
        _int(ev["instances"], "eval.instances", 1, n)
    from blct.model.locomotion import PRESETS

    for key, valid in (("worlds", tuple(PRESETS)), ("splits", scenarios.SPLITS)):
        value = ev.get(key, [])
        if not isinstance(value, list | tuple) or any(v not in valid for v in value):
            raise ConfigError(f"eval.{key} must be a list of {list(valid)}, got {value!r}")
    _int(ev.get("noise_seeds", 1), "eval.noise_seeds")
    try:
        SimParams.from_dict(cfg.get("sim") or {})
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"sim: {exc}") from exc


def _ppo_config(train: Mapping[str, Any], cfg: Mapping[str, Any]) -> PPOConfig:
    """The run's :class:`PPOConfig`: the ``train.*`` PPO fields, the run's ``seed`` and
    the lower level's ``projection_coef`` (a property of the lower level, so its key is
    ``lower.projection_coef``; PPO applies it)."""
    try:
        return PPOConfig(**{k: train[k] for k in PPO_TRAIN_FIELDS if k in train},
                         seed=int(cfg.get("seed", 0)),
                         projection_coef=float((cfg.get("lower") or {}).get("projection_coef",
                                                                            0.0)))
    except (TypeError, ValueError) as exc:
        raise ConfigError(str(exc).replace("PPOConfig.", "train.")) from exc


# ---------------------------------------------------------------------- the typed config
@dataclass(frozen=True)
class ScenarioConfig:
    """``scenario``: which generator, the training pool's size and hard-regime share."""

    name: str
    pool_size: int = 1
    hard_fraction: float = 0.0


@dataclass(frozen=True)
class TrainConfig:
    """``train``: the budget, the network and the record's cadence; ``ppo`` holds every
    :class:`PPOConfig` field (``seed`` and ``lower.projection_coef`` included)."""

    total_steps: int
    num_envs: int
    hidden: tuple[int, ...]
    init_log_std: float
    eval_every: int
    val_instances: int
    checkpoint_every: int
    ppo: PPOConfig


@dataclass(frozen=True)
class EvalConfig:
    """``eval``: the final evaluation (``instances=None``: the whole test set)."""

    enabled: bool = True
    gif: bool = True
    instances: int | None = None
    worlds: tuple[str, ...] = ()
    splits: tuple[str, ...] = ()
    noise_seeds: int = 3


LowerConfig = NoLowerConfig | QPLowerConfig | NLSLowerConfig


@dataclass(frozen=True)
class RunConfig:
    """A run's whole configuration, typed: built once, by :meth:`from_dict`, from Hydra's
    resolved dict or a saved ``config.yaml``, and passed as this object to everything a
    job runs. :meth:`to_dict` is the dict it was built from (key order included), which
    is what ``config.yaml`` and a checkpoint's ``config`` hold."""

    scenario: ScenarioConfig
    lower: LowerConfig
    train: TrainConfig
    sim: SimParams
    eval: EvalConfig
    mode: str = "train"
    checkpoint: str | None = None
    resume: str | None = None
    resume_force: bool = False
    eval_use_checkpoint_config: bool = False
    seed: int = 0
    device: str = "cpu"
    threads: int = 1
    source: Mapping[str, Any] = field(default_factory=dict, compare=False, repr=False)

    @classmethod
    def from_dict(cls, cfg: Mapping[str, Any]) -> RunConfig:
        """Validate a resolved run config (:func:`validate`: :class:`ConfigError` naming
        the first bad key) and build its typed form."""
        validate(cfg)
        scen, tr, ev = cfg["scenario"], cfg["train"], dict(cfg.get("eval") or {})
        low = dict(cfg.get("lower") or {})
        if low.get("name") == "nls" and "solver" in low:
            low["solver"] = dict(low["solver"] or {})
        instances = ev.get("instances")
        return cls(
            scenario=ScenarioConfig(scen["name"], int(scen.get("pool_size", 1)),
                                    float(scen.get("hard_fraction", 0.0))),
            lower=LOWER_CONFIGS[low["name"]](**low),
            train=TrainConfig(int(tr["total_steps"]), int(tr["num_envs"]),
                              tuple(int(h) for h in tr["hidden"]), float(tr["init_log_std"]),
                              int(tr["eval_every"]), int(tr["val_instances"]),
                              int(tr["checkpoint_every"]), _ppo_config(tr, cfg)),
            sim=SimParams.from_dict(cfg.get("sim") or {}),
            eval=EvalConfig(bool(ev.get("enabled", True)), bool(ev.get("gif", True)),
                            None if instances is None else int(instances),
                            tuple(ev.get("worlds") or ()), tuple(ev.get("splits") or ()),
                            int(ev.get("noise_seeds", 3))),
            mode=str(cfg.get("mode", "train")),
            checkpoint=None if cfg.get("checkpoint") is None else str(cfg["checkpoint"]),
            resume=None if cfg.get("resume") is None else str(cfg["resume"]),
            resume_force=bool(cfg.get("resume_force", False)),
            eval_use_checkpoint_config=bool(cfg.get("eval_use_checkpoint_config", False)),
            seed=int(cfg.get("seed", 0)), device=str(cfg.get("device", "cpu")),
            threads=int(cfg.get("threads", 1)), source=copy.deepcopy(dict(cfg)),
        )

    def to_dict(self) -> dict[str, Any]:
        """The plain dict this config was built from (``config.yaml``'s content)."""
        return copy.deepcopy(dict(self.source))


# ---------------------------------------------------------------------- resume
def overridden_keys(overrides: Iterable[str]) -> list[str]:
    """The dotted keys a list of Hydra command-line overrides sets (``+a.b=1`` → ``a.b``)."""
    out = []
    for item in overrides:
        key = item.split("=", 1)[0].lstrip("~+")
        if key and not key.startswith("hydra"):
            out.append(key.split("@", 1)[0])
    return out


def _leaves(tree: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(tree, Mapping):
        out: dict[str, Any] = {}
        for k, v in tree.items():
            out.update(_leaves(v, f"{prefix}{k}."))
        return out if out or not prefix else {prefix[:-1]: {}}
    return {prefix[:-1]: tree}


def _covered(path: str, keys: Iterable[str]) -> bool:
    return any(path == k or path.startswith(k + ".") for k in keys)


def _set(tree: dict[str, Any], path: str, value: Any) -> None:
    *head, last = path.split(".")
    for part in head:
        tree = tree.setdefault(part, {})
    tree[last] = value


def resume_config(saved: Mapping[str, Any], asked: Mapping[str, Any],
                  overridden: Iterable[str], force: bool = False) -> dict[str, Any]:
    """The configuration a resumed run continues with.

    ``saved`` is the run's stored config, ``asked`` the one composed from today's command
    line, ``overridden`` the dotted keys that command line set (:func:`overridden_keys`).
    Values the user did not type are taken from ``saved`` (nothing needs repeating); a
    typed value that differs from the stored one is applied when its key is in
    :data:`RESUME_MAY_CHANGE` (or ``force``), and otherwise refused with every conflict
    listed.
    """
    keys = [f"{k}.name" if k in CONFIG_GROUPS else k for k in overridden]
    # ``locomotion=<preset>`` is packaged into sim.locomotion: every field is the preset's
    keys = ["sim.locomotion" if k == "locomotion" else k for k in keys]
    out = copy.deepcopy(dict(saved))
    old, new = _leaves(saved), _leaves(asked)
    conflicts = []
    for path, value in new.items():
        if path in old and old[path] == value:
            continue
        if not _covered(path, keys):
            if path not in old:  # a key newer than the run: today's default
                _set(out, path, value)
            continue
        if force or _covered(path, RESUME_MAY_CHANGE):
            _set(out, path, value)
        else:
            conflicts.append(f"{path}: run has {old.get(path, '<unset>')!r}, asked {value!r}")
    if conflicts:
        raise ConfigError(
            "resume asks for a different experiment than the run it continues:\n  "
            + "\n  ".join(conflicts)
            + f"\nonly {', '.join(RESUME_MAY_CHANGE)} may change on resume; drop those "
            "overrides (the run's own values are used) or add resume_force=true"
        )
    return out
