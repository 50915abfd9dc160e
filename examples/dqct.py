"""Train BLCT on a DQCT scenario and evaluate it on the scenario's 100 test instances.

    python examples/dqct.py +scenario=left
    python examples/dqct.py +scenario=left lower.gradient=implicit     # ablation
    python examples/dqct.py +scenario=left lower=none                  # plain RL
    python examples/dqct.py +scenario=left lower=nls                   # NLS lower level (theseus)
    python examples/dqct.py +scenario=left sim.reward.progress=5       # any SimParams field
    python examples/dqct.py +scenario=left locomotion=ideal sim.tracking_tau=0.2  # plain lag
    python examples/dqct.py resume=runs/left/qp-detached/<time>        # the run's own config
    python examples/dqct.py +scenario=left mode=eval checkpoint=<run>/checkpoints/best.pt

The configuration is ``configs/dqct`` (the package ``blct.conf``); the job is
:func:`blct.experiments.job.run_job`, which logs (to the console and the run folder's
``dqct.log``) the run folder first, then the progress and the evaluation summary.
This script only wires Hydra's command line to it.
"""

from __future__ import annotations

import os
import shutil
import sys
from pathlib import Path

# Idle OpenMP workers sleep instead of spinning (set before torch loads its OpenMP runtime):
# with threads>1 and another process on a core, spinning workers made training 14x slower
# (60k steps: 124 s vs 8.7 s passive, 6.2 s with threads=1); an explicit setting wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from blct.checkpoint import CheckpointError
from blct.experiments.job import run_job, unknown_command_line_keys
from blct.run_config import ConfigError


@hydra.main(version_base=None, config_path="pkg://blct.conf", config_name="dqct")
def main(cfg: DictConfig) -> None:
    hydra_dir = Path(HydraConfig.get().runtime.output_dir)
    overrides = list(HydraConfig.get().overrides.task)
    plain = OmegaConf.to_container(cfg, resolve=True)
    try:
        run_job(plain, hydra_dir, overrides)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
    except CheckpointError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(1)
    finally:
        _drop_if_unused(hydra_dir, plain)


def _drop_if_unused(hydra_dir: Path, cfg: dict) -> None:
    """A resumed (or refused) run writes into its own folder: remove the one Hydra made for
    this invocation when it holds nothing but Hydra's own files."""
    if not hydra_dir.is_dir() or (hydra_dir / "config.yaml").exists():
        return
    if all(p.name in (".hydra", "dqct.log") for p in hydra_dir.iterdir()):
        shutil.rmtree(hydra_dir, ignore_errors=True)


if __name__ == "__main__":
    if (unknown := unknown_command_line_keys(sys.argv[1:])) is not None:
        print(f"error: {unknown}", file=sys.stderr)
        sys.exit(2)
    main()
