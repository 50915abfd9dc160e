"""PPO (gradient mode ``none``) on gymnasium ``Pendulum-v1``: a sanity benchmark of
:mod:`bilevel.rl.ppo` against established PPO implementations.

Goal: mean return ≥ −250 over ≥ 10 deterministic evaluation episodes within 300k steps
(Stable-Baselines3's zoo reaches ≈ −170…−200 on this task with its tuned PPO).

    .venv/bin/python bench/pendulum.py                    # seed 0, 300k steps
    .venv/bin/python bench/pendulum.py --seeds 0 1 2      # the table over three seeds

Hyperparameters (the defaults below) follow the SB3 zoo's Pendulum entry — γ = 0.9,
λ = 0.95, lr 1e-3, 10 epochs, observation and reward normalisation — with plain Gaussian
exploration (no gSDE) and an initial std of ≈ 0.6 in action units.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bilevel import BilevelPolicy  # noqa: E402
from bilevel.rl.config import PPOConfig  # noqa: E402
from bilevel.rl.envs import GymVectorAdapter  # noqa: E402
from bilevel.rl.ppo import PPO  # noqa: E402

GOAL = -250.0


@dataclass
class BenchResult:
    seed: int
    final_return: float
    best_return: float
    wall_s: float
    curve: list[tuple[int, float, float]]  # (steps, train return, eval return)


def make_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=300_000, help="training steps per seed")
    p.add_argument("--seeds", type=int, nargs="+", default=[0], help="seeds to run")
    p.add_argument("--seed", type=int, default=None, help="a single seed (overrides --seeds)")
    p.add_argument("--eval-every", type=int, default=50_000, help="steps between evaluations")
    p.add_argument("--eval-episodes", type=int, default=10, help="deterministic episodes")
    p.add_argument("--num-envs", type=int, default=8)
    p.add_argument("--num-steps", type=int, default=250, help="rollout length per env")
    p.add_argument("--minibatches", type=int, default=32)
    p.add_argument("--epochs", type=int, default=10)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--gamma", type=float, default=0.9)
    p.add_argument("--gae-lambda", type=float, default=0.95)
    p.add_argument("--ent-coef", type=float, default=0.0)
    p.add_argument("--clip-coef", type=float, default=0.2)
    p.add_argument("--max-grad-norm", type=float, default=0.5)
    p.add_argument("--init-log-std", type=float, default=-0.5)
    p.add_argument("--hidden", type=int, nargs="+", default=[64, 64])
    p.add_argument("--no-anneal", action="store_true", help="constant learning rate")
    p.add_argument("--no-norm-reward", action="store_true")
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument("--quiet", action="store_true")
    return p


def run(args: argparse.Namespace, seed: int) -> BenchResult:
    torch.manual_seed(seed)
    env = GymVectorAdapter.make("Pendulum-v1", num_envs=args.num_envs)
    eval_env = GymVectorAdapter.make("Pendulum-v1", num_envs=args.eval_episodes)
    policy = BilevelPolicy(
        env.obs_dim, env.act_dim, gradient="none", hidden=tuple(args.hidden),
        init_log_std=args.init_log_std, action_scale=env.action_high,
    )
    config = PPOConfig(
        num_steps=args.num_steps, gamma=args.gamma, gae_lambda=args.gae_lambda,
        num_minibatches=args.minibatches, update_epochs=args.epochs, clip_coef=args.clip_coef,
        ent_coef=args.ent_coef, max_grad_norm=args.max_grad_norm, learning_rate=args.lr,
        anneal_lr=not args.no_anneal, norm_obs=True, norm_reward=not args.no_norm_reward,
        seed=seed,
    )
    ppo = PPO(policy, env, config)
    curve: list[tuple[int, float, float]] = []
    next_eval = args.eval_every
    train_returns: list[float] = []
    start = time.perf_counter()

    def evaluate(steps: int) -> None:
        ret = ppo.evaluate(eval_env, args.eval_episodes, seed=10_000 + seed)["return"]
        recent = [r for r in train_returns[-5:] if not math.isnan(r)]
        train = sum(recent) / len(recent) if recent else float("nan")
        curve.append((steps, train, ret))
        if not args.quiet:
            print(f"  seed {seed} steps {steps:>7d}  train {train:8.1f}  eval {ret:8.1f}  "
                  f"({time.perf_counter() - start:5.1f} s)", flush=True)

    def callback(stats: dict[str, float]) -> None:
        nonlocal next_eval
        train_returns.append(stats.get("episode/return", float("nan")))
        if stats["steps"] >= next_eval or stats["steps"] >= args.steps:
            evaluate(int(stats["steps"]))
            next_eval += args.eval_every

    ppo.train(args.steps, callback)
    if not curve or curve[-1][0] != ppo.global_step:
        evaluate(ppo.global_step)
    wall = time.perf_counter() - start
    env.close()
    eval_env.close()
    return BenchResult(seed, curve[-1][2], max(c[2] for c in curve), wall, curve)


def main(argv: list[str] | None = None) -> list[BenchResult]:
    args = make_parser().parse_args(argv)
    torch.set_num_threads(args.threads)
    seeds = [args.seed] if args.seed is not None else args.seeds
    results = [run(args, seed) for seed in seeds]

    checkpoints = [c[0] for c in results[0].curve]
    print(f"\nPendulum-v1, PPO mode 'none', {args.eval_episodes} deterministic episodes "
          f"per evaluation (goal ≥ {GOAL:.0f})")
    print("steps    | " + " | ".join(f"seed {r.seed:>3d}" for r in results))
    for i, steps in enumerate(checkpoints):
        row = [f"{r.curve[i][2]:8.1f}" if i < len(r.curve) else " " * 8 for r in results]
        print(f"{steps:>8d} | " + " | ".join(row))
    for r in results:
        ok = "PASS" if r.final_return >= GOAL else "FAIL"
        print(f"seed {r.seed}: final {r.final_return:7.1f}  best {r.best_return:7.1f}  "
              f"wall {r.wall_s:6.1f} s  {ok}")
    return results


if __name__ == "__main__":
    main()
