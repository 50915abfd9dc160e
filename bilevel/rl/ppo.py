"""PPO for :class:`~bilevel.BilevelPolicy`, CleanRL style.

The whole algorithm, top to bottom:

1. :meth:`PPO.collect` runs the policy for ``num_steps`` steps in each of the ``N``
   batched environments (:class:`~bilevel.rl.envs.BatchedEnv`). It stores observations
   (normalised, as the policy saw them), the lower level's *contexts*, the policy's
   *samples* (``PolicyStep.sample``: what the Gaussian produced, not necessarily what was
   executed), log-probabilities, values, (scaled) rewards and episode ends. Truncated
   episodes are bootstrapped with V(``info["final_obs"]``); terminated ones are not.
2. :func:`compute_gae` turns them into advantages and returns (GAE(λ)).
3. :meth:`PPO.update` runs ``update_epochs`` passes of ``num_minibatches`` minibatches of
   the clipped surrogate, the (optionally clipped) value loss, the entropy bonus and the
   projection-residual penalty, with global gradient-norm clipping. The stored samples are
   re-scored with ``policy.evaluate(obs, context, sample)`` using the stored contexts, so
   every gradient mode (``none``, ``detached``, ``straight_through``, ``implicit``) trains
   through the same code: the mode only changes how ``evaluate`` builds the distribution.
4. :meth:`PPO.iterate` = one collect + update, returning a flat dict of statistics;
   :meth:`PPO.train` repeats it.

Observation normalisation (running mean/std, clipped) is applied once, when an
observation arrives from the environment; the normalised observation is what the policy
acts on and what the buffer stores, so collection and update see identical inputs. Use
:meth:`PPO.normalize_obs` (or :meth:`PPO.predict`) to apply the same statistics at
evaluation time. Reward normalisation divides rewards by a running standard deviation of
the discounted return, like Stable-Baselines3's ``VecNormalize``.

Optimiser: :class:`Adam` here is torch's Adam (the default single-tensor update, the
same arithmetic in the same order, so the same seed gives the same bytes) without
``torch.optim``'s machinery: building any ``torch.optim`` optimiser imports
``torch._dynamo`` (≈ 1.7 s of every command's start-up on a 2-core CPU). Its
``state_dict`` is ``torch.optim.Adam``'s, so checkpoints load either way.

Randomness: :class:`PPO` seeds torch's global generator with ``config.seed`` (the policy
samples from it) and resets the environment with that seed on the first rollout. A
checkpoint (:meth:`PPO.state_dict`) holds the generator states too, and the environment's
state when the environment offers ``state_dict`` / ``load_state_dict``; training then
resumes exactly. Without it the environment is reset on the first rollout after loading.

Layout: the :class:`PPO` class below is the algorithm in reading order (collect, update,
iterate, train, evaluate), kept whole (≈ 390 lines, which puts this file over the usual
400) so that it reads top to bottom as one page of CleanRL does; its pieces live beside
it: :mod:`~bilevel.rl.config` (:class:`PPOConfig`), :mod:`~bilevel.rl.rollout` (storage,
GAE), :mod:`~bilevel.rl.normalize` (observation / reward normalisation),
:mod:`~bilevel.rl.adam` (the optimiser) and :mod:`~bilevel.rl.checkpoint` (resume state).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor, nn

from bilevel.info import FAILED, RELAXED, SOLVED
from bilevel.rl import checkpoint
from bilevel.rl.adam import Adam
from bilevel.rl.config import PPOConfig
from bilevel.rl.envs import BatchedEnv, index_context, map_context, stack_contexts
from bilevel.rl.evaluation import evaluate_episodes
from bilevel.rl.normalize import RewardScaler, RunningMeanStd
from bilevel.rl.policy import BilevelPolicy, Context
from bilevel.rl.rollout import Rollout, _ProjectionTally, compute_gae, explained_variance


class PPO:
    """Proximal policy optimisation of a :class:`~bilevel.BilevelPolicy` on a batched env.

    Args:
        policy: the actor-critic; everything runs on its device and in its dtype.
        env: a :class:`~bilevel.rl.envs.BatchedEnv` (tensors are moved between the env's
            device and the policy's as needed).
        config: hyperparameters, see :class:`PPOConfig`.
        projection_metrics: also report how the lower level changed the executed actions
            (``projection/*`` keys of :meth:`iterate`). Off by default: the keys include
            wall times, which would make a byte-reproducible record depend on the machine.
    """

    #: ``projection/*`` statistics that measure the machine rather than the learning.
    PROJECTION_TIMING_KEYS = ("projection/us_per_call", "projection/us_per_action")

    def __init__(
        self,
        policy: BilevelPolicy,
        env: BatchedEnv,
        config: PPOConfig | None = None,
        projection_metrics: bool = False,
    ) -> None:
        self.config = config = config if config is not None else PPOConfig()
        config.validate()
        if env.obs_dim != policy.obs_dim:
            raise ValueError(f"env.obs_dim={env.obs_dim} != policy.obs_dim={policy.obs_dim}")
        if env.act_dim != policy.act_dim:
            raise ValueError(f"env.act_dim={env.act_dim} != policy.act_dim={policy.act_dim}")
        batch = config.num_steps * env.num_envs
        if config.num_minibatches > batch:
            raise ValueError(
                f"PPOConfig.num_minibatches={config.num_minibatches} exceeds the rollout size "
                f"num_steps × num_envs = {batch}"
            )
        self.policy, self.env = policy, env
        self.projection_metrics = bool(projection_metrics)
        param = next(policy.parameters())
        self.device, self.dtype = param.device, param.dtype
        torch.manual_seed(config.seed)
        self.optimizer = Adam(policy.parameters(), lr=config.learning_rate, eps=config.adam_eps)
        self.obs_rms = RunningMeanStd((env.obs_dim,), self.device) if config.norm_obs else None
        self.reward_scaler = (
            RewardScaler(env.num_envs, config.gamma, config.clip_reward, self.device)
            if config.norm_reward else None
        )
        self.global_step = 0
        self.iteration = 0
        self.total_steps: int | None = None  # set by train(); drives anneal_lr
        self._next_obs: Tensor | None = None  # normalised observation to act on next
        self._next_context: Context = None

    # ------------------------------------------------------------------ observations
    def normalize_obs(self, obs: Tensor, update: bool = False) -> Tensor:
        """Observations as the policy sees them (on the policy's device).

        ``update=True`` also folds ``obs`` into the running statistics (training only).
        """
        obs = obs.to(self.device, self.dtype)
        if self.obs_rms is None:
            return obs
        if update:
            self.obs_rms.update(obs)
        std = torch.sqrt(self.obs_rms.var + 1e-8)
        normed = ((obs - self.obs_rms.mean) / std).to(obs.dtype)
        return normed.clamp(-self.config.clip_obs, self.config.clip_obs)

    def _to_device(self, context: Context) -> Context:
        return map_context(context, lambda x: x.to(self.device))

    @torch.no_grad()
    def predict(self, obs: Tensor, context: Context = None, deterministic: bool = True) -> Tensor:
        """The action to execute for raw observations (normalised with frozen statistics)."""
        step = self.policy.act(self.normalize_obs(obs), self._to_device(context), deterministic)
        return step.action

    # ------------------------------------------------------------------ collect
    @torch.no_grad()
    def collect(self) -> Rollout:
        """Run the policy for ``num_steps`` steps per environment; compute advantages."""
        cfg, env, policy = self.config, self.env, self.policy
        T, N, dev, dt = cfg.num_steps, env.num_envs, self.device, self.dtype
        if self._next_obs is None:
            obs, context = env.reset(seed=cfg.seed + self.iteration)
            self._next_obs = self.normalize_obs(obs, update=True)
            self._next_context = self._to_device(context)
            if self.reward_scaler is not None:
                self.reward_scaler.returns.zero_()

        obs_buf = torch.zeros(T, N, env.obs_dim, device=dev, dtype=dt)
        sample_buf = torch.zeros(T, N, env.act_dim, device=dev, dtype=dt)
        logp_buf = torch.zeros(T, N, device=dev, dtype=dt)
        value_buf = torch.zeros(T, N, device=dev, dtype=dt)
        reward_buf = torch.zeros(T, N, device=dev, dtype=dt)
        term_buf = torch.zeros(T, N, dtype=torch.bool, device=dev)
        done_buf = torch.zeros(T, N, dtype=torch.bool, device=dev)
        trunc_value_buf = torch.zeros(T, N, device=dev, dtype=dt)  # V(final_obs) where truncated
        bootstrap_buf = torch.zeros(T, N, dtype=torch.bool, device=dev)
        contexts: list[Context] = []
        episode_metrics: dict[str, list[Tensor]] = {}
        n_qp = n_unsolved = n_relaxed = n_failed = 0
        active_sum = 0.0
        proj = _ProjectionTally() if self.projection_metrics else None

        policy.eval()
        for t in range(T):
            obs, context = self._next_obs, self._next_context
            step = policy.act(obs, context)
            next_obs, reward, terminated, truncated, next_context, info = env.step(
                step.action.to(env.device)
            )
            reward = reward.to(dev, dt)
            terminated = terminated.to(dev, torch.bool)
            truncated = truncated.to(dev, torch.bool)
            done = terminated | truncated

            obs_buf[t] = obs
            contexts.append(map_context(context, torch.clone))
            sample_buf[t] = step.sample
            logp_buf[t] = step.log_prob
            value_buf[t] = step.value
            term_buf[t] = terminated
            done_buf[t] = done
            reward_buf[t] = (
                self.reward_scaler(reward, done) if self.reward_scaler is not None else reward
            )

            # Truncated (not terminated) episodes: bootstrap from the true last observation.
            bootstrap = truncated & ~terminated
            if bool(bootstrap.any()):
                final_obs = self.normalize_obs(info["final_obs"])
                trunc_value_buf[t] = torch.where(
                    bootstrap, policy.value(final_obs), torch.zeros_like(reward)
                )
                bootstrap_buf[t] = bootstrap

            metrics = info.get("episode_metrics")
            if metrics and bool(done.any()):
                for key, value in metrics.items():
                    episode_metrics.setdefault(key, []).append(
                        value.to(dev, dt)[done]
                    )

            if step.info is not None:
                n_qp += step.info.status.numel()
                n_unsolved += int((step.info.status != SOLVED).sum())
                n_relaxed += int((step.info.status == RELAXED).sum())
                n_failed += int((step.info.status == FAILED).sum())
                active_sum += float(step.info.active.sum())
                if proj is not None:
                    proj.add(step)

            self._next_obs = self.normalize_obs(next_obs, update=True)
            self._next_context = self._to_device(next_context)
            self.global_step += N

        last_value = policy.value(self._next_obs)
        next_values = torch.cat([value_buf[1:], last_value.unsqueeze(0)])
        next_values = torch.where(bootstrap_buf, trunc_value_buf, next_values)
        advantages, returns = compute_gae(
            reward_buf, value_buf, next_values, term_buf, done_buf, cfg.gamma, cfg.gae_lambda
        )
        lower_stats: dict[str, float] = {}
        if n_qp > 0:
            lower_stats = {
                "lower/unsolved_frac": n_unsolved / n_qp,
                "lower/relaxed_frac": n_relaxed / n_qp,
                "lower/failed_frac": n_failed / n_qp,
                "lower/active_mean": active_sum / n_qp,
            }
        return Rollout(
            obs=obs_buf,
            contexts=stack_contexts(contexts),
            samples=sample_buf,
            log_probs=logp_buf,
            values=value_buf,
            rewards=reward_buf,
            terminated=term_buf,
            dones=done_buf,
            next_values=next_values,
            advantages=advantages,
            returns=returns,
            episode_metrics={k: torch.cat(v) for k, v in episode_metrics.items()},
            lower_stats=lower_stats,
            projection_stats=proj.stats() if proj is not None and proj.calls else None,
        )

    # ------------------------------------------------------------------ update
    def update(self, rollout: Rollout) -> dict[str, float]:
        """PPO epochs over a rollout; returns mean losses and diagnostics."""
        cfg, policy = self.config, self.policy
        flat = lambda x: x.reshape(-1, *x.shape[2:])  # noqa: E731  (T, N, ...) -> (T·N, ...)
        b_obs, b_samples = flat(rollout.obs), flat(rollout.samples)
        b_logp, b_values = flat(rollout.log_probs), flat(rollout.values)
        b_adv, b_returns = flat(rollout.advantages), flat(rollout.returns)
        batch = b_obs.shape[0]
        use_residual = cfg.projection_coef > 0 and policy.gradient != "none"
        # Modes none / detached never read the context unless the residual penalty
        # projects μ: gathering it per minibatch would only copy memory.
        reads_context = use_residual or policy.gradient not in ("none", "detached")
        b_ctx = map_context(rollout.contexts, flat) if reads_context else None

        sums: dict[str, float] = {}
        n_updates = 0
        approx_kl = torch.zeros((), device=self.device)
        stop = False
        policy.train()
        for _ in range(cfg.update_epochs):
            perm = torch.randperm(batch, device=self.device)
            for idx in torch.tensor_split(perm, cfg.num_minibatches):
                ev = policy.evaluate(
                    b_obs[idx], index_context(b_ctx, idx) if reads_context else None,
                    b_samples[idx],
                    projection_residual=use_residual,
                )
                logratio = ev.log_prob - b_logp[idx]
                ratio = logratio.exp()
                with torch.no_grad():
                    old_approx_kl = (-logratio).mean()
                    approx_kl = ((ratio - 1) - logratio).mean()
                    clipfrac = ((ratio - 1.0).abs() > cfg.clip_coef).float().mean()
                if cfg.target_kl is not None and float(approx_kl) > 1.5 * cfg.target_kl:
                    stop = True
                    break

                adv = b_adv[idx]
                if cfg.norm_adv and adv.numel() > 1:
                    adv = (adv - adv.mean()) / (adv.std() + 1e-8)

                # Clipped surrogate objective.
                pg_loss1 = -adv * ratio
                pg_loss2 = -adv * ratio.clamp(1 - cfg.clip_coef, 1 + cfg.clip_coef)
                pg_loss = torch.max(pg_loss1, pg_loss2).mean()

                # Value loss, optionally clipped around the old estimate.
                if cfg.clip_vloss:
                    v_unclipped = (ev.value - b_returns[idx]) ** 2
                    v_clipped = b_values[idx] + (ev.value - b_values[idx]).clamp(
                        -cfg.clip_coef, cfg.clip_coef
                    )
                    v_loss = 0.5 * torch.max(v_unclipped, (v_clipped - b_returns[idx]) ** 2)
                    v_loss = v_loss.mean()
                else:
                    v_loss = 0.5 * ((ev.value - b_returns[idx]) ** 2).mean()

                entropy = ev.entropy.mean()
                residual = ev.projection_residual.mean()
                loss = pg_loss - cfg.ent_coef * entropy + cfg.vf_coef * v_loss
                if use_residual:
                    loss = loss + cfg.projection_coef * residual

                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                grad_norm = nn.utils.clip_grad_norm_(policy.parameters(), cfg.max_grad_norm)
                self.optimizer.step()

                n_updates += 1
                for key, value in (
                    ("loss/policy", pg_loss), ("loss/value", v_loss), ("loss/entropy", entropy),
                    ("loss/projection", residual), ("loss/total", loss),
                    ("old_approx_kl", old_approx_kl), ("clipfrac", clipfrac),
                    ("grad_norm", grad_norm),
                ):
                    sums[key] = sums.get(key, 0.0) + float(value.detach())
            if stop:
                break

        stats = {key: value / max(n_updates, 1) for key, value in sums.items()}
        stats["approx_kl"] = float(approx_kl)
        stats["num_updates"] = float(n_updates)
        stats["early_stop"] = float(stop)
        stats["explained_variance"] = explained_variance(b_values, b_returns)
        stats["policy_std"] = float(policy.log_std.detach().exp().mean())
        return stats

    # ------------------------------------------------------------------ loop
    def iterate(self) -> dict[str, float]:
        """One collect + update. Returns a flat dict of floats:

        - ``steps``, ``iteration``, ``fps`` (steps per second of this iteration),
          ``time/collect``, ``time/update``, ``learning_rate``, ``reward_mean`` (of the
          possibly scaled rewards);
        - ``loss/policy``, ``loss/value``, ``loss/entropy``, ``loss/projection``,
          ``loss/total``, ``old_approx_kl``, ``clipfrac``, ``grad_norm`` (means over the
          minibatch updates), ``approx_kl`` (of the last minibatch), ``num_updates``,
          ``early_stop``, ``explained_variance``, ``policy_std``;
        - ``episode/<key>``: mean of each ``info["episode_metrics"]`` entry over the episodes
          that finished during the rollout (absent when none did), ``episode/count``;
        - with a lower level: ``lower/unsolved_frac`` (status != solved),
          ``lower/relaxed_frac``, ``lower/failed_frac`` and ``lower/active_mean`` (active
          inequality rows per instance) over the executed actions' QPs;
        - with ``projection_metrics=True`` and a lower level: ``projection/changed_frac``
          (share of executed actions z differing from the sample a, beyond 1e-5·(1+‖a‖∞)),
          ``projection/distance_mean`` and ``projection/distance_max`` (‖z − a‖₂),
          ``projection/solved``, ``projection/relaxed``, ``projection/failed`` (counts),
          ``projection/calls``, and the wall times ``projection/us_per_call`` (one batched
          lower-level call) and ``projection/us_per_action`` (that call / batch size).
        """
        cfg = self.config
        start = time.perf_counter()
        if cfg.anneal_lr and self.total_steps:
            frac = max(1.0 - self.global_step / self.total_steps, 0.0)
            for group in self.optimizer.param_groups:
                group["lr"] = frac * cfg.learning_rate
        steps_before = self.global_step
        rollout = self.collect()
        collect_time = time.perf_counter() - start
        stats = self.update(rollout)
        self.iteration += 1
        elapsed = time.perf_counter() - start

        stats.update(rollout.lower_stats)
        if rollout.projection_stats:
            stats.update(rollout.projection_stats)
        for key, values in rollout.episode_metrics.items():
            stats[f"episode/{key}"] = float(values.mean()) if values.numel() else float("nan")
        stats["episode/count"] = float(
            next(iter(rollout.episode_metrics.values())).numel()
            if rollout.episode_metrics else 0
        )
        stats.update({
            "steps": float(self.global_step),
            "iteration": float(self.iteration),
            "fps": (self.global_step - steps_before) / max(elapsed, 1e-9),
            "time/collect": collect_time,
            "time/update": elapsed - collect_time,
            "learning_rate": float(self.optimizer.param_groups[0]["lr"]),
            "reward_mean": float(rollout.rewards.mean()),
        })
        return stats

    def train(
        self,
        total_steps: int,
        callback: Callable[[dict[str, float]], bool | None] | None = None,
    ) -> list[dict[str, float]]:
        """Iterate until ``global_step >= total_steps``; ``callback(stats)`` returning
        ``False`` stops early. Returns the statistics of every iteration."""
        if total_steps < 1:
            raise ValueError(f"total_steps must be positive, got {total_steps}")
        self.total_steps = int(total_steps)
        history = []
        while self.global_step < self.total_steps:
            stats = self.iterate()
            history.append(stats)
            if callback is not None and callback(stats) is False:
                break
        return history

    # ------------------------------------------------------------------ evaluation
    @torch.no_grad()
    def evaluate(
        self,
        env: BatchedEnv,
        num_episodes: int = 10,
        deterministic: bool = True,
        seed: int | None = None,
    ) -> dict[str, float]:
        """Mean episode metrics of the current policy on a separate (evaluation) env.

        Each of the env's N copies runs its first ``ceil(num_episodes / N)`` episodes (so
        short episodes are not over-represented); normalisation statistics are frozen.
        Needs the env to report ``info["episode_metrics"]``.
        """
        self.policy.eval()
        return evaluate_episodes(lambda obs, context: self.predict(obs, context, deterministic),
                                 env, num_episodes, seed, who="PPO.evaluate")

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume exactly; loadable with ``torch.load(weights_only=True)``."""
        return checkpoint.state_dict(self)

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a :meth:`state_dict` (the config is kept as constructed)."""
        checkpoint.load_state_dict(self, state)

