"""SAC for a :class:`~bilevel.rl.sac_policy.BilevelActor`: an off-policy upper level whose
actor gradient crosses the lower level.

Why an off-policy learner beside PPO: PPO's score-function gradient never passes through
the projection (its gradient modes only move the Gaussian's mean), so the choice between
``implicit``, ``straight_through`` and ``detached`` hardly matters there. SAC's actor
ascends ∂Q/∂(action), carried back through the lower level: there the Jacobian of z*
— exact, identity, or none — decides what the actor learns (the "zero gradient" problem
of projections onto a constraint set). How each mode enters the losses is in
:mod:`bilevel.rl.sac_policy` and docs/design.md §3.1.

The algorithm, top to bottom (CleanRL's ``sac_continuous_action``, with N batched envs):

1. :meth:`SAC.collect` steps every environment ``train_freq`` times: uniformly random
   samples for the first ``learning_starts`` steps, the actor's after; the executed action
   is z*(sample). The replay buffer (:class:`~bilevel.rl.replay.ReplayBuffer`) keeps the
   observation and its context, the sample *and* the executed action, the reward, the
   true successor (``info["final_obs"]`` where an episode ended, with
   ``info["final_context"]`` when the env gives it) and whether it terminated.
2. :meth:`SAC.update` runs ``gradient_steps`` critic updates on minibatches: the twin
   critics regress r + γ(1 − terminated)(min Q_target(s', ·) − α log π(a'|s')) on the
   critic's action of the stored transition; every ``policy_frequency`` critic updates
   the actor (α log π(a|s) − min Q(s, actor_action)) and, with ``autotune``, log α are
   updated that many times; the targets follow by Polyak averaging.
3. :meth:`SAC.iterate` = collect + update, returning a flat dict of statistics;
   :meth:`SAC.train` repeats it and averages the statistics over windows of steps.

Observations are used as the environment gives them (SAC is not normalised here, as in
CleanRL and Stable-Baselines3). Randomness: :class:`SAC` seeds torch's global generator
with ``config.seed`` (the critics' initialisation, exploration, minibatches) and resets the
environment with that seed on the first step; :meth:`SAC.state_dict` holds the generator
states, the replay buffer, every network and optimiser, and the environment's state when
it offers ``state_dict``, so training resumes exactly (:mod:`bilevel.rl.checkpoint`).
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable
from dataclasses import fields
from typing import Any

import torch
from torch import Tensor, nn

from bilevel.info import FAILED, RELAXED, SOLVED
from bilevel.rl import checkpoint
from bilevel.rl.adam import Adam
from bilevel.rl.envs import BatchedEnv, map_context
from bilevel.rl.evaluation import evaluate_episodes
from bilevel.rl.policy import Context
from bilevel.rl.replay import ReplayBuffer
from bilevel.rl.rollout import _ProjectionTally
from bilevel.rl.sac_config import SACConfig
from bilevel.rl.sac_policy import ActorStep, BilevelActor, TwinCritic


class SAC:
    """Soft actor-critic of a :class:`~bilevel.rl.sac_policy.BilevelActor` on a batched env.

    Args:
        actor: the actor (its lower level and gradient mode); everything runs on its
            device and in its dtype.
        env: a :class:`~bilevel.rl.envs.BatchedEnv`.
        config: hyperparameters, see :class:`~bilevel.rl.sac_config.SACConfig`.
        critic: the twin critics (default :class:`TwinCritic` with the actor's hidden sizes,
            built after seeding); the target critics are a copy.
        projection_metrics: also report how the lower level changed the executed actions
            (``projection/*`` keys, as :class:`~bilevel.rl.ppo.PPO`'s; they include wall
            times).
    """

    def __init__(
        self,
        actor: BilevelActor,
        env: BatchedEnv,
        config: SACConfig | None = None,
        critic: TwinCritic | None = None,
        projection_metrics: bool = False,
    ) -> None:
        self.config = config = config if config is not None else SACConfig()
        config.validate()
        if env.obs_dim != actor.obs_dim:
            raise ValueError(f"env.obs_dim={env.obs_dim} != actor.obs_dim={actor.obs_dim}")
        if env.act_dim != actor.act_dim:
            raise ValueError(f"env.act_dim={env.act_dim} != actor.act_dim={actor.act_dim}")
        if env.num_envs > config.buffer_size:
            raise ValueError(f"SACConfig.buffer_size={config.buffer_size} is smaller than "
                             f"one step of the {env.num_envs} environments")
        self.actor, self.env = actor, env
        self.projection_metrics = bool(projection_metrics)
        param = next(actor.parameters())
        self.device, self.dtype = param.device, param.dtype
        torch.manual_seed(config.seed)
        if critic is None:
            critic = TwinCritic(actor.obs_dim, actor.act_dim, actor.hidden)
        self.critic = critic.to(self.device, self.dtype)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.log_alpha = nn.Parameter(torch.tensor(math.log(config.alpha) if config.alpha > 0
                                                   else -math.inf, device=self.device))
        self.target_entropy = (float(config.target_entropy) if config.target_entropy is not None
                               else -float(actor.act_dim))
        self.actor_optimizer = Adam(actor.parameters(), lr=config.actor_lr, eps=config.adam_eps)
        self.critic_optimizer = Adam(self.critic.parameters(), lr=config.critic_lr,
                                     eps=config.adam_eps)
        self.alpha_optimizer = Adam([self.log_alpha], lr=config.alpha_lr, eps=config.adam_eps)
        self.buffer = ReplayBuffer(config.buffer_size, env.obs_dim, env.act_dim,
                                   self.device, self.dtype)
        self.global_step = 0  # environment steps, all envs counted
        self.iteration = 0
        self.num_updates = 0  # critic updates
        self.total_steps: int | None = None  # set by train()
        self._next_obs: Tensor | None = None
        self._next_context: Context = None

    @property
    def alpha(self) -> float:
        return float(self.log_alpha.detach().exp())

    def _to_device(self, context: Context) -> Context:
        return map_context(context, lambda x: x.to(self.device))

    @torch.no_grad()
    def predict(self, obs: Tensor, context: Context = None, deterministic: bool = True) -> Tensor:
        """The action to execute for observations (z* of the squashed mean by default)."""
        obs = obs.to(self.device, self.dtype)
        return self.actor.act(obs, self._to_device(context), deterministic).action

    # ------------------------------------------------------------------ collect
    @torch.no_grad()
    def collect(self) -> dict[str, Any]:
        """Step every env ``train_freq`` times into the buffer; returns the tallies."""
        cfg, env, actor = self.config, self.env, self.actor
        if self._next_obs is None:
            obs, context = env.reset(seed=cfg.seed + self.iteration)
            self._next_obs = obs.to(self.device, self.dtype)
            self._next_context = self._to_device(context)
        episodes: dict[str, list[Tensor]] = {}
        lower = {"qp": 0, "unsolved": 0, "relaxed": 0, "failed": 0, "active": 0.0}
        proj = _ProjectionTally() if self.projection_metrics else None
        actor.eval()
        for _ in range(cfg.train_freq):
            obs, context = self._next_obs, self._next_context
            if self.global_step < cfg.learning_starts:
                sample = (torch.rand(env.num_envs, env.act_dim, device=self.device,
                                     dtype=self.dtype) * 2 - 1) * actor.action_scale
                step: ActorStep = actor.execute(sample, context)
            else:
                step = actor.act(obs, context)
            next_obs, reward, terminated, truncated, next_context, info = env.step(
                step.action.to(env.device))
            next_obs = next_obs.to(self.device, self.dtype)
            next_context = self._to_device(next_context)
            done = (terminated | truncated).to(self.device)
            final_obs = info["final_obs"].to(self.device, self.dtype)
            final_context = self._to_device(info.get("final_context", next_context))
            self.buffer.add(obs, context, step.sample, step.action, reward.to(self.device),
                            final_obs, final_context, terminated.to(self.device))
            metrics = info.get("episode_metrics")
            if metrics and bool(done.any()):
                for key, value in metrics.items():
                    episodes.setdefault(key, []).append(value.to(self.device)[done])
            if step.info is not None:
                status = step.info.status
                lower["qp"] += status.numel()
                lower["unsolved"] += int((status != SOLVED).sum())
                lower["relaxed"] += int((status == RELAXED).sum())
                lower["failed"] += int((status == FAILED).sum())
                lower["active"] += float(step.info.active.sum())
                if proj is not None:
                    proj.add(step)
            self._next_obs, self._next_context = next_obs, next_context
            self.global_step += env.num_envs
        return {"episodes": {k: torch.cat(v) for k, v in episodes.items()}, "lower": lower,
                "projection": proj.stats() if proj is not None and proj.calls else None}

    # ------------------------------------------------------------------ update
    def update(self) -> dict[str, float]:
        """``gradient_steps`` critic updates (and the delayed actor / α updates)."""
        cfg, actor, critic = self.config, self.actor, self.critic
        sums: dict[str, float] = {}

        def add(key: str, value: Tensor | float) -> None:
            sums[key] = sums.get(key, 0.0) + float(value)

        actor.train()
        for _ in range(cfg.gradient_steps):
            batch = self.buffer.sample_batch(cfg.batch_size)
            alpha = self.log_alpha.detach().exp()
            with torch.no_grad():
                next_sample, next_logp = actor.sample(batch.next_obs)
                next_action = actor.target_action(next_sample, batch.next_context)
                q1_t, q2_t = self.critic_target(batch.next_obs, next_action)
                soft = torch.min(q1_t, q2_t) - alpha * next_logp
                target = batch.reward + cfg.gamma * (~batch.terminated).to(soft.dtype) * soft
            q1, q2 = critic(batch.obs, actor.critic_action(batch.sample, batch.action))
            critic_loss = ((q1 - target) ** 2).mean() + ((q2 - target) ** 2).mean()
            self.critic_optimizer.zero_grad(set_to_none=True)
            critic_loss.backward()
            if cfg.max_grad_norm is not None:
                nn.utils.clip_grad_norm_(critic.parameters(), cfg.max_grad_norm)
            self.critic_optimizer.step()
            self.num_updates += 1
            add("loss/critic", critic_loss.detach())
            add("q_mean", q1.detach().mean())
            add("critic_updates", 1.0)

            if self.num_updates % cfg.policy_frequency == 0:
                for _ in range(cfg.policy_frequency):  # CleanRL: the delay made up at once
                    sample, logp = actor.sample(batch.obs)
                    q1_pi, q2_pi = critic(batch.obs, actor.actor_action(sample, batch.context))
                    actor_loss = (alpha * logp - torch.min(q1_pi, q2_pi)).mean()
                    self.actor_optimizer.zero_grad(set_to_none=True)
                    actor_loss.backward()
                    if cfg.max_grad_norm is not None:
                        nn.utils.clip_grad_norm_(actor.parameters(), cfg.max_grad_norm)
                    self.actor_optimizer.step()
                    add("loss/actor", actor_loss.detach())
                    add("entropy", -logp.detach().mean())
                    add("actor_updates", 1.0)
                    if cfg.autotune:
                        alpha_loss = -(self.log_alpha.exp()
                                       * (logp.detach() + self.target_entropy)).mean()
                        self.alpha_optimizer.zero_grad(set_to_none=True)
                        alpha_loss.backward()
                        self.alpha_optimizer.step()
                        alpha = self.log_alpha.detach().exp()
                        add("loss/alpha", alpha_loss.detach())
            if self.num_updates % cfg.target_frequency == 0:
                with torch.no_grad():
                    for p, p_t in zip(critic.parameters(), self.critic_target.parameters()):
                        p_t.lerp_(p, cfg.tau)
        n_critic, n_actor = sums.pop("critic_updates", 0.0), sums.pop("actor_updates", 0.0)
        stats = {k: v / max(n_critic if k in ("loss/critic", "q_mean") else n_actor, 1.0)
                 for k, v in sums.items()}
        stats.update({"num_updates": n_critic, "actor_updates": n_actor})
        return stats

    # ------------------------------------------------------------------ loop
    def iterate(self) -> dict[str, float]:
        """One collect + update (no update before ``learning_starts`` steps). Returns:

        - ``steps``, ``iteration``, ``fps``, ``time/collect``, ``time/update``, ``alpha``;
        - once learning: ``loss/critic``, ``q_mean`` (means over the critic updates),
          ``loss/actor``, ``entropy`` (−log π of the actor's samples), ``loss/alpha``
          (autotune) (means over the actor updates, absent when none ran),
          ``num_updates``, ``actor_updates``;
        - ``episode/<key>``: mean of each ``info["episode_metrics"]`` entry over the episodes
          that finished (absent when none did), ``episode/count``;
        - with a lower level: ``lower/*`` (as :meth:`PPO.iterate`) and, with
          ``projection_metrics``, ``projection/*``.
        """
        start = time.perf_counter()
        steps_before = self.global_step
        collected = self.collect()
        collect_time = time.perf_counter() - start
        stats = self.update() if self.global_step >= self.config.learning_starts else {}
        self.iteration += 1
        elapsed = time.perf_counter() - start
        lower = collected["lower"]
        if lower["qp"]:
            n = lower["qp"]
            stats.update({"lower/unsolved_frac": lower["unsolved"] / n,
                          "lower/relaxed_frac": lower["relaxed"] / n,
                          "lower/failed_frac": lower["failed"] / n,
                          "lower/active_mean": lower["active"] / n})
        if collected["projection"]:
            stats.update(collected["projection"])
        episodes = collected["episodes"]
        for key, values in episodes.items():
            stats[f"episode/{key}"] = float(values.mean())
        stats["episode/count"] = float(next(iter(episodes.values())).numel() if episodes else 0)
        stats.update({
            "steps": float(self.global_step), "iteration": float(self.iteration),
            "fps": (self.global_step - steps_before) / max(elapsed, 1e-9),
            "time/collect": collect_time, "time/update": elapsed - collect_time,
            "alpha": self.alpha,
        })
        return stats

    def train(
        self,
        total_steps: int,
        callback: Callable[[dict[str, float]], bool | None] | None = None,
        log_every: int = 1000,
    ) -> list[dict[str, float]]:
        """Iterate until ``global_step >= total_steps``; ``callback(stats)`` (every
        iteration) returning ``False`` stops early. Returns one row per ``log_every``
        environment steps: the iterations' statistics averaged (:func:`window_mean`)."""
        if total_steps < 1:
            raise ValueError(f"total_steps must be positive, got {total_steps}")
        if log_every < 1:
            raise ValueError(f"log_every must be positive, got {log_every}")
        self.total_steps = int(total_steps)
        history: list[dict[str, float]] = []
        window: list[dict[str, float]] = []
        window_start = float(self.global_step)
        next_log = (self.global_step // log_every + 1) * log_every
        while self.global_step < self.total_steps:
            stats = self.iterate()
            window.append(stats)
            stop = callback is not None and callback(stats) is False
            if self.global_step >= next_log or self.global_step >= self.total_steps or stop:
                history.append(window_mean(window, window_start))
                window, window_start = [], float(self.global_step)
                next_log = (self.global_step // log_every + 1) * log_every
            if stop:
                break
        return history

    # ------------------------------------------------------------------ evaluation
    @torch.no_grad()
    def evaluate(self, env: BatchedEnv, num_episodes: int = 10, deterministic: bool = True,
                 seed: int | None = None) -> dict[str, float]:
        """Mean episode metrics of the current actor on a separate (evaluation) env, as
        :meth:`PPO.evaluate` (:func:`~bilevel.rl.evaluation.evaluate_episodes`)."""
        self.actor.eval()
        return evaluate_episodes(lambda obs, context: self.predict(obs, context, deterministic),
                                 env, num_episodes, seed, who="SAC.evaluate")

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume exactly (the replay buffer included); loadable with
        ``torch.load(weights_only=True)``."""
        return {
            "actor": self.actor.state_dict(), "critic": self.critic.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "log_alpha": self.log_alpha.detach().clone(),
            "actor_optimizer": self.actor_optimizer.state_dict(),
            "critic_optimizer": self.critic_optimizer.state_dict(),
            "alpha_optimizer": self.alpha_optimizer.state_dict(),
            "buffer": self.buffer.state_dict(),
            "global_step": self.global_step, "iteration": self.iteration,
            "num_updates": self.num_updates, "total_steps": self.total_steps,
            "rng": checkpoint.rng_state(self.device),
            "config": {f.name: getattr(self.config, f.name) for f in fields(self.config)},
            **checkpoint.env_state(self),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a :meth:`state_dict` (the config is kept as constructed)."""
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.critic_target.load_state_dict(state["critic_target"])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
        self.actor_optimizer.load_state_dict(state["actor_optimizer"])
        self.critic_optimizer.load_state_dict(state["critic_optimizer"])
        self.alpha_optimizer.load_state_dict(state["alpha_optimizer"])
        self.buffer.load_state_dict(state["buffer"])
        self.global_step, self.iteration = int(state["global_step"]), int(state["iteration"])
        self.num_updates = int(state["num_updates"])
        self.total_steps = state.get("total_steps")
        checkpoint.load_rng_state(state["rng"], self.device)
        checkpoint.load_env_state(self, state)


def window_mean(rows: list[dict[str, float]], start_steps: float) -> dict[str, float]:
    """Average iteration statistics over a window that began at ``start_steps``:
    ``episode/*`` weighted by ``episode/count`` (summed), ``steps`` / ``iteration`` /
    ``alpha`` the last, ``fps`` the window's steps per second, the rest plain means over
    the rows that have them."""
    out: dict[str, float] = {}
    count = sum(r.get("episode/count", 0.0) for r in rows)
    for key in dict.fromkeys(k for r in rows for k in r):
        present = [r for r in rows if key in r]
        if key == "episode/count":
            out[key] = count
        elif key.startswith("episode/"):
            total = sum(r[key] * r["episode/count"] for r in present)
            out[key] = total / count if count else float("nan")
        elif key in ("steps", "iteration", "alpha"):
            out[key] = present[-1][key]
        elif key != "fps":
            out[key] = sum(r[key] for r in present) / len(present)
    seconds = sum(r["time/collect"] + r["time/update"] for r in rows)
    out["fps"] = (rows[-1]["steps"] - start_steps) / max(seconds, 1e-9)
    return out


__all__ = ["SAC", "window_mean"]
