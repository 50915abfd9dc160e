"""Train BLCT on a DQCT scenario and evaluate it on the scenario's 100 test instances.

    python examples/dqct.py +scenario=left
    python examples/dqct.py +scenario=left lower.gradient=implicit     # ablation
    python examples/dqct.py +scenario=left lower=none                  # plain RL
    python examples/dqct.py +scenario=left lower=nls                   # NLS lower level (theseus)
    python examples/dqct.py +scenario=left resume=runs/left/qp-detached/<time>
    python examples/dqct.py +scenario=left mode=eval checkpoint=<run>/checkpoints/best.pt

Everything reusable is in :mod:`blct.train`; this script only wires Hydra to it.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from blct import scenarios
from blct.train import (
    CheckpointError,
    build_lower,
    evaluation_ppo,
    load_checkpoint,
    policy_mode,
    run_evaluation,
    sim_params,
    train,
)

CONFIGS = str(Path(__file__).resolve().parent.parent / "configs")


@hydra.main(version_base=None, config_path=CONFIGS, config_name="dqct")
def main(cfg: DictConfig) -> None:
    if "scenario" not in cfg:
        print(f"choose a scenario: +scenario={{{','.join(scenarios.SCENARIOS)}}}", file=sys.stderr)
        sys.exit(2)
    if cfg.mode not in ("train", "eval"):
        print(f"mode must be 'train' or 'eval', got {cfg.mode!r}", file=sys.stderr)
        sys.exit(2)
    plain = OmegaConf.to_container(cfg, resolve=True)
    try:  # bad values fail here, before any work, with the valid choices listed
        scenarios.make_generator(cfg.scenario.name)
        policy_mode(plain["lower"])
        build_lower(plain["lower"], sim_params(plain))
    except (ValueError, TypeError, ImportError) as exc:  # ImportError: lower=nls sans theseus
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
    run_dir = Path(HydraConfig.get().runtime.output_dir)
    if cfg.resume:
        resume = Path(cfg.resume)
        run_dir = resume.parent.parent if resume.is_file() else resume
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config.yaml").write_text(OmegaConf.to_yaml(cfg, resolve=True))
    try:
        if cfg.mode == "eval":
            if not cfg.checkpoint:
                print("mode=eval needs checkpoint=<path to a .pt file or a run folder>",
                      file=sys.stderr)
                sys.exit(2)
            ppo = evaluation_ppo(plain, load_checkpoint(cfg.checkpoint))
        else:
            ppo = train(plain, run_dir)
            best = run_dir / "checkpoints" / "best.pt"
            if best.exists():
                ppo = evaluation_ppo(plain, load_checkpoint(best))
    except CheckpointError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(1)
    if cfg.eval.enabled:
        summary = run_evaluation(ppo, plain, run_dir)
        shown = {k: v for k, v in summary.items() if k != "per_instance"}
        print(json.dumps(shown, indent=2))
    print(f"run folder: {run_dir}")


if __name__ == "__main__":
    main()
