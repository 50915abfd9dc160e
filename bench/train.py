"""Throughput of the default training (``examples/dqct.py +scenario=left``'s configuration,
composed in-process) and its time to 98 % validation success.

Each world of ``--locomotion`` (default: ``go1``, the training world, and ``ideal``) trains
the default configuration for ``--steps`` environment steps (seed 0, one thread, into a
temporary run folder) in ``--rounds`` interleaved rounds (``bench/_interleave.py``: go1,
ideal, then ideal, go1, …). Per world: environment steps per second of the whole
``train()`` call (wall and CPU time of the process; rollouts, PPO updates, the validation
at the last iteration, checkpoints), and the median per-iteration rate of ``timing.csv``
(``fps``: collect + update, no validation). Medians [min–max] over the rounds; the ratio of
medians of each world to the first; the machine's load.

Time to success: the first row of ``--run``'s ``metrics.csv`` (default: the committed
``results/blct/left``, a run of today's default command) whose ``val/success_rate`` is at
least ``--success``; its wall time is read from the run's ``timing.csv`` where the folder
has one (a run folder of ``examples/dqct.py`` does; the committed record keeps
``metrics.csv`` only), and otherwise estimated from this benchmark's first world: the
iterations up to that row at the median iteration time of this benchmark's runs, plus one
validation every ``train.eval_every`` iterations (one validation as ``train()`` runs it,
timed after the rounds on the last run's policy).

The budget is short (``--steps 50000``: 7 iterations of 256 × 32 steps), so the learning
rate schedule (annealed over ``total_steps``) differs from the default run's: the figures
are throughput, not learning.

    .venv/bin/python bench/train.py                        # go1 and ideal, 50k steps, 2 rounds
    .venv/bin/python bench/train.py --locomotion go1 --rounds 1 --run runs/left/<time>
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as examples/dqct.py
os.environ.setdefault("TQDM_DISABLE", "1")  # no progress bars in the table's output

import argparse  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import math  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from blct.experiments.job import compose  # noqa: E402
from blct.experiments.train import read_metrics, train  # noqa: E402
from blct.run_config import RunConfig  # noqa: E402

sys.path.insert(0, str(ROOT / "bench"))
from _interleave import Load, Sample, interleave, rate, ratio_of_medians, stat  # noqa: E402


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=50_000, help="environment steps per run")
    p.add_argument("--locomotion", nargs="+", default=["go1", "ideal"],
                   help="worlds (locomotion presets) trained; ratios are to the first")
    p.add_argument("--rounds", type=int, default=2, help="interleaved rounds")
    p.add_argument("--scenario", default="left")
    p.add_argument("--override", nargs="*", default=[],
                   help="further Hydra overrides of the composed configuration")
    p.add_argument("--run", type=Path, default=ROOT / "results" / "blct" / "left",
                   help="run folder whose metrics.csv gives the time to success")
    p.add_argument("--success", type=float, default=0.98, help="validation success threshold")
    p.add_argument("--json", type=Path, default=None, help="also write the figures here")
    return p


def config(args: argparse.Namespace, world: str) -> RunConfig:
    cfg = compose([f"+scenario={args.scenario}", f"locomotion={world}",
                   f"train.total_steps={args.steps}", *args.override])
    return RunConfig.from_dict(cfg)


def one_run(cfg: RunConfig, iters: dict[str, list], world: str, last: dict):
    def cell() -> int:
        with tempfile.TemporaryDirectory() as tmp:
            ppo = train(cfg, Path(tmp))
            iters[world].append(read_metrics(Path(tmp) / "timing.csv"))
            last[world] = ppo
            return int(ppo.global_step)

    return cell


def iteration_time(timing: list[dict[str, float]], eval_every: int) -> float:
    """Median seconds of an iteration of a run's timing.csv, the first (warm-up) and those
    after a validation (its time lands in the next iteration's wall_time_s) left out."""
    walls = [r["wall_time_s"] for r in timing]
    deltas = [b - a for a, b in zip([0.0, *walls[:-1]], walls, strict=True)]
    plain = [d for r, d in zip(timing, deltas, strict=True)
             if int(r["iteration"]) > 1 and (int(r["iteration"]) - 1) % eval_every != 0]
    return statistics.median(plain or deltas)


def validation_time(cfg: RunConfig, ppo) -> float:
    """Wall seconds of one validation as train() runs it (its policy, its instances)."""
    from blct.experiments.build import validation_set
    from blct.experiments.evaluate import evaluate, policy_controller
    from blct.lower.modes import lower_context

    t0 = time.perf_counter()
    evaluate(policy_controller(ppo), cfg.scenario.name, ppo.env.params,
             instances=validation_set(cfg), device=cfg.device,
             context=lower_context(cfg.lower)).summary()
    return time.perf_counter() - t0


def time_to_success(run: Path, threshold: float) -> dict[str, float | str | None]:
    rows = read_metrics(run / "metrics.csv")
    hit = next((r for r in rows if r.get("val/success_rate", -1.0) >= threshold), None)
    if hit is None:
        return {"run": str(run), "steps": None}
    out: dict[str, float | str | None] = {"run": str(run), "steps": hit["steps"],
                                          "iteration": hit["iteration"]}
    timing = read_metrics(run / "timing.csv")
    at = [r for r in timing if r.get("iteration") == hit["iteration"]]
    out["wall_s_recorded"] = at[0]["wall_time_s"] if at else None
    return out


def main(argv: list[str] | None = None) -> dict:
    args = parser().parse_args(argv)
    logging.getLogger("blct").setLevel(logging.WARNING)
    worlds = list(dict.fromkeys(args.locomotion))
    cfgs = {w: config(args, w) for w in worlds}
    iters: dict[str, list[list[dict[str, float]]]] = {w: [] for w in worlds}
    last: dict = {}
    load = Load()
    samples: dict[str, list[Sample]] = interleave(
        {w: one_run(cfgs[w], iters, w, last) for w in worlds}, args.rounds)
    load.stop()
    cfg0 = cfgs[worlds[0]]
    print(f"Default training (+scenario={args.scenario}{' ' if args.override else ''}"
          f"{' '.join(args.override)}), {args.steps} environment steps per run "
          f"({cfg0.train.num_envs} envs), one thread, seed 0; {args.rounds} interleaved "
          f"rounds; steps/s median [min–max] over the rounds; × = ratio of medians to "
          f"{worlds[0]} over the same rounds. Machine: {load}.\n")
    print("| world | train() steps/s (wall) | train() steps/s (CPU) | iteration steps/s "
          "(timing.csv fps) | × " + worlds[0] + " (wall / CPU) |")
    print("|---|---:|---:|---:|---:|")
    out: dict = {"load": load.as_dict(), "args": {k: str(v) for k, v in vars(args).items()},
                 "worlds": {}}
    for w in worlds:
        fps = [statistics.median(r["fps"] for r in t[1:] or t) for t in iters[w]]
        ratio = "—" if w == worlds[0] else (
            f"{ratio_of_medians(samples[w], samples[worlds[0]], 'wall', rate):.2f} / "
            f"{ratio_of_medians(samples[w], samples[worlds[0]], 'cpu', rate):.2f}")
        print(f"| {w} | {stat(rate(samples[w])).fmt(',.0f')} | "
              f"{stat(rate(samples[w], 'cpu')).fmt(',.0f')} | {stat(fps).fmt(',.0f')} | "
              f"{ratio} |")
        out["worlds"][w] = {"wall_steps_per_s": rate(samples[w]),
                            "cpu_steps_per_s": rate(samples[w], "cpu"), "iteration_fps": fps}
    tts = time_to_success(args.run, args.success)
    if tts["steps"] is None:
        print(f"\n{args.run}: validation success never reached {args.success:g}.")
    else:
        t_iter = statistics.median(iteration_time(t, cfg0.train.eval_every)
                                   for t in iters[worlds[0]])
        t_val = validation_time(cfg0, last[worlds[0]])
        it = int(tts["iteration"])
        est = it * t_iter + math.ceil(it / cfg0.train.eval_every) * t_val
        tts |= {"wall_s_estimated": est, "iteration_s": t_iter, "validation_s": t_val}
        rec = tts["wall_s_recorded"]
        print(f"\nTime to {args.success:.0%} validation success, {args.run}'s metrics.csv: "
              f"first at {int(tts['steps']):,} steps (iteration {it}); "
              + (f"{rec:.0f} s wall in its timing.csv; " if rec is not None else
                 "its folder has no timing.csv; ")
              + f"estimated at this benchmark's {worlds[0]} rates ({t_iter:.2f} s per "
              f"iteration, {t_val:.1f} s per validation (timed after the rounds, on the last "
              f"policy) every {cfg0.train.eval_every}): ≈ {est:.0f} s.")
    out["time_to_success"] = tts
    if args.json is not None:
        args.json.write_text(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
