"""Action-constrained RL (Kasaura et al. 2023 tasks) with a bilevel policy.

    python examples/acrl.py task=hc_o mode=detached seed=0
    python examples/acrl.py task=h_m mode=implicit total_steps=100000
    python examples/acrl.py task=r_l2 mode=straight_through
    python examples/acrl.py task=hc_o mode=implicit_penalty projection_coef=0.1
    python examples/acrl.py task=hc_o task.formulation=auxiliary   # 6 auxiliary variables

The configuration is ``configs/acrl`` (the package ``acrl.conf``); the job is
:func:`acrl.train.run`. This script only wires Hydra's command line to it.
"""

from __future__ import annotations

import os
import shutil
import sys
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the acrl package

import hydra  # noqa: E402
from hydra.core.hydra_config import HydraConfig  # noqa: E402
from omegaconf import DictConfig, OmegaConf  # noqa: E402

from acrl.train import run  # noqa: E402


@hydra.main(version_base=None, config_path="pkg://acrl.conf", config_name="acrl")
def main(cfg: DictConfig) -> None:
    plain = OmegaConf.to_container(cfg, resolve=True)
    run_dir = Path(HydraConfig.get().runtime.output_dir)
    try:
        out = run(plain, run_dir)
    except ValueError as exc:
        _drop_if_unused(run_dir)
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
    print(f"return {out['return']:.1f}, executed violations {out['violations']:.0f}, "
          f"steps {out['steps']}")
    print(f"run folder: {out['run_dir']}")


def _drop_if_unused(run_dir: Path) -> None:
    """A refused run writes nothing: remove the folder Hydra made for it when it holds
    nothing but Hydra's own files (run() checks the configuration before writing)."""
    if run_dir.is_dir() and all(p.name in (".hydra", "acrl.log") for p in run_dir.iterdir()):
        shutil.rmtree(run_dir, ignore_errors=True)


if __name__ == "__main__":
    main()
