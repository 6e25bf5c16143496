"""The actor's rollout worker, in-process (no network): policy weights in, rollout chunk dicts out.

``ActorCore`` owns one batched ``G1Env``; ``load_weights`` takes a ``policy_weights`` body (params + obs
normaliser + version) from the learner; ``rollout(T)`` runs T control steps on all envs and returns a
``rollout_chunk`` body (common/wire/messages.py). The prior reward r^D of the windows is asked for *here*, before the
chunk is published, through an injected ``reward_fn`` (the service passes ``RewardClient.rewards``): see
docs/actor.md for why the actor and not the learner asks.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import torch

from common import methods
from common.config import Config
from common.devices import resolve_device
from common.env import observations, perturbations
from common.env.curriculum import (
    CommandCurriculum,
    PushCurriculum,
    SmoothedVelocity,
    SurvivalCurriculum,
    chunk_decay,
    ema_alpha,
    push_outcome_masks,
    quality_by_mode,
    tracking_quality,
)
from common.env.curriculum import check_state as check_curriculum_state
from common.env.env import G1Env
from common.prior import features
from common.prior.dynamics_reward import DynamicsRewardModel, commands_from_windows
from common.rl.networks import ActorPolicy, GaussianActor, RunningMeanStd, fixed_params, param_spec
from common.wire import messages as msgs
from common.wire.codec import WireError

# r^D for raw windows [N, W] -> (rewards [N], D outputs [N], discriminator version)
RewardFn = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, int]]

LOCAL_INCARNATION = "local"  # the incarnation of a locally initialised policy (``init_policy``: tests, benches)
_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


class FastSampler:
    """The hot path of ``ActorPolicy.act`` with the normaliser and sigma cached as tensors once per version.

    Same maths as the learner's evaluation (``RunningMeanStd.normalize_torch``, then the diagonal Gaussian
    log-density of torch's Normal): log pi(a|o) = sum_i -(a_i - mu_i)^2 / (2 sigma_i^2) - log sigma_i - log sqrt(2 pi).
    It skips building a torch Distribution (with argument validation) every control step.
    """

    def __init__(self, policy: ActorPolicy, device: torch.device | None = None) -> None:
        norm = policy.obs_norm
        self.device = device or torch.device("cpu")
        # env.device: a copy of the actor (its forward is the mean, product inputs included) lives there (the
        # policy itself stays on the CPU for other users)
        net: torch.nn.Module = policy.actor
        self.net = net if self.device.type == "cpu" else copy.deepcopy(net).to(self.device)
        self.mean = torch.as_tensor(norm.mean, dtype=torch.float32, device=self.device)
        self.std = torch.as_tensor(norm.std(), dtype=torch.float32, device=self.device)  # the learner's divisor
        self.clip = float(norm.clip)
        log_std = policy.actor.log_std.detach().clone().to(self.device)
        self.sigma, self.log_sigma = log_std.exp(), log_std

    @torch.inference_mode()
    def act(self, obs: np.ndarray, generator: torch.Generator) -> tuple[np.ndarray, np.ndarray]:
        o = ((torch.from_numpy(obs).to(self.device) - self.mean) / self.std).clamp(-self.clip, self.clip)  # [E, Do]
        mu = self.net(o)  # [E, A]
        # the noise comes from the actor's CPU generator whatever the device: the same seed, the same episodes
        a = mu + self.sigma * torch.randn(mu.shape, generator=generator).to(self.device)
        lp = (-((a - mu) ** 2) / (2 * self.sigma**2) - self.log_sigma - _HALF_LOG_2PI).sum(-1)  # [E]
        return a.cpu().numpy(), lp.cpu().numpy()


class ActorCore:
    """E envs + the current policy; ``rollout(T)`` -> chunk body. Metrics via ``metrics()``."""

    def __init__(
        self,
        cfg: Config,
        actor_id: str,
        *,
        num_envs: int | None = None,
        seed: int | None = None,
        reward_fn: RewardFn | None = None,
        dynamics_model: DynamicsRewardModel | None = None,
    ) -> None:
        self.cfg, self.actor_id = cfg, actor_id
        self.method_spec = methods.spec(cfg.ppo.method)  # what the prior needs: common/methods.py
        self.device = resolve_device(cfg.env.device, "env.device")  # policy inference (FastSampler)
        self.kinematic = methods.prior_input_for(cfg) == "kinematic"  # the prior scores kinematic windows
        base_seed = cfg.env.seed if seed is None else seed
        self.env = G1Env(cfg, num_envs=num_envs, seed=base_seed, kinematic=self.kinematic)
        ec = cfg.env
        self.curriculum: SurvivalCurriculum | None = None
        if ec.curriculum == "survival":  # perturbations start off and follow the measured survival time
            self.curriculum = SurvivalCurriculum(
                dt=self.env.dt,
                cap_s=ec.episode_length_s,
                up_s=ec.curriculum_up_s,
                down_s=ec.curriculum_down_s,
                step=ec.curriculum_step,
            )
            self.env.level = 0.0
        self.push_curriculum: PushCurriculum | None = None
        if ec.push_curriculum == "success":  # the push magnitude follows the fraction of pushes survived
            self.push_curriculum = PushCurriculum(
                up=ec.push_success_up,
                down=ec.push_success_down,
                step=ec.push_curriculum_step,
                window_s=ec.push_success_window_s if ec.push_success_baseline else 0.0,
            )
            self.env.push_level = 0.0
        self.push_window_steps = max(1, int(round(ec.push_success_window_s / self.env.dt)))
        self.command_curriculum: CommandCurriculum | None = None
        # the unlock order of the dataset's command modes (a mode the dataset lacks is skipped)
        self.command_order = [m for m in ec.command_mode_order if m in self.env.command_modes]
        if ec.command_curriculum == "tracking":  # command modes join as the policy tracks the ones it has
            self.command_curriculum = CommandCurriculum(
                n_modes=len(self.command_order),
                active=min(ec.command_modes_start, len(self.command_order)),
                up=ec.command_curriculum_up,
                hold=ec.command_curriculum_hold,
                start=ec.command_modes_start,
                decay=chunk_decay(ec.rollout_steps * self.env.dt, ec.command_curriculum_window_s),
            )
            self._set_command_modes(self.command_curriculum.active)
        # the velocity the curriculum's tracking quality compares with the command, averaged over the gait's sway
        self.smoothed_velocity = SmoothedVelocity(ema_alpha(self.env.dt, ec.command_curriculum_smooth_s))
        self.E, self.A = self.env.E, self.env.A
        self.actor_products = observations.actor_products(cfg.ppo.command_clock_inputs, self.A)
        self._velocity_restart = np.ones(self.env.E, bool)  # envs reset since the last step: their average restarts
        self.reward_fn = reward_fn
        self.dynamics_model = dynamics_model  # the Dynamics Reward baseline (eq. 11) is computed in the actor
        with torch.random.fork_rng(devices=[]):  # the template's init must not move the global RNG
            template = GaussianActor(
                self.env.obs_dim, self.A, cfg.ppo.actor_hidden, cfg.ppo.activation, 0.0, self.actor_products
            )
        self.param_spec = param_spec(template)  # what published weights must match (names, shapes, dtypes)
        self.fixed_params = fixed_params(template)  # and the values that are not learned
        self.policy: ActorPolicy | None = None
        self.incarnation = ""  # of the learner process whose weights are loaded ('' = unknown / init_policy)
        self.sampler: FastSampler | None = None
        self.generator = torch.Generator().manual_seed(base_seed + 1)
        self.kin_windows = (
            features.WindowBuffer(self.E, features.AMP_WINDOW, features.KIN_DIM) if self.kinematic else None
        )
        self.obs, self.critic_obs = self.env.reset()
        self.seq = 0
        self._kin_valid: dict[int, np.ndarray] = {}  # seq -> [T, E] validity of that chunk's AMP windows
        self.ep_return = np.zeros(self.E)
        self.ep_length = np.zeros(self.E, dtype=np.int64)
        self.counters: dict[str, float] = {
            "chunks_total": 0.0,
            "env_steps_total": 0.0,
            "episodes_total": 0.0,
            "falls_total": 0.0,
            "timeouts_total": 0.0,
            "weights_loaded_total": 0.0,
            "weights_rejected_total": 0.0,
            "reward_failures_total": 0.0,
            "curriculum_adopted_total": 0.0,
        }
        self.last: dict[str, float] = {}

    def _set_command_modes(self, n: int) -> None:
        """Sample the first ``n`` modes of env.command_mode_order (from the next command resample on)."""
        first = set(self.command_order[:n])
        self.env.commands.active = np.array([m in first for m in self.env.command_modes])

    # -----------------------------------------------------------------------------------------------------------
    # Policy

    def check_weights(self, body: Mapping[str, Any]) -> None:
        """Raise WireError (counted) unless a decoded ``policy_weights`` body fits this actor's network: parameter
        names, shapes and dtypes, normaliser size (``messages.check_policy_weights_for``). The service runs it
        in the subscriber callback, so unusable weights never take a queue slot."""
        try:
            msgs.check_policy_weights_for(body, self.param_spec, self.env.obs_dim, self.fixed_params)
        except WireError:
            self.counters["weights_rejected_total"] += 1
            raise

    def load_weights(self, body: Mapping[str, Any]) -> int:
        """Install a ``policy_weights`` body; returns its version. Bad weights raise ValueError naming the field
        and leave the previous policy in place: everything is checked before anything is adopted."""
        try:
            clean = msgs.validate("policy_weights", body)
        except WireError as e:
            self.counters["weights_rejected_total"] += 1
            raise ValueError(f"policy_weights: {e}") from e
        try:
            self.check_weights(clean)
        except WireError as e:
            raise ValueError(f"policy_weights: {e}") from e
        try:
            policy = ActorPolicy.from_weights(
                clean,
                hidden=self.cfg.ppo.actor_hidden,
                activation=self.cfg.ppo.activation,
                obs_clip=self.cfg.ppo.obs_clip,
            )
        except (KeyError, ValueError, RuntimeError) as e:  # not expected after the checks above
            self.counters["weights_rejected_total"] += 1
            raise ValueError(f"policy_weights: {e}") from e
        self.policy, self.sampler = policy, FastSampler(policy, self.device)
        self.incarnation = str(body.get("incarnation") or "")
        self.adopt_curriculum(clean.get("curriculum") or {})  # checked on decode: cannot raise here
        self.counters["weights_loaded_total"] += 1
        return policy.version

    def curriculum_state(self) -> dict[str, float]:
        """The state of every curriculum this actor runs (common/env/curriculum.py ``STATE_BOUNDS`` keys)."""
        out: dict[str, float] = {}
        for c in (self.curriculum, self.push_curriculum, self.command_curriculum):
            if c is not None:
                out |= c.state()
        return out

    def adopt_curriculum(self, state: Mapping[str, float]) -> bool:
        """Go on from a curriculum state (the learner's newest, published with its weights), but only before this
        actor's first chunk: a running actor's own state is newer. Keys of curricula this actor does not run
        are ignored. ValueError for a bad state (nothing adopted); True if anything was."""
        if self.seq > 0 or not state:
            return False
        if (why := check_curriculum_state(state)) is not None:
            raise ValueError(f"curriculum: {why}")
        took = False
        if self.curriculum is not None and self.curriculum.load(state):
            self.env.level, took = self.curriculum.level, True
        if self.push_curriculum is not None and self.push_curriculum.load(state):
            self.env.push_level, took = self.push_curriculum.level, True
        if self.command_curriculum is not None and self.command_curriculum.load(state):
            self._set_command_modes(self.command_curriculum.active)
            took = True
        if took:
            self.counters["curriculum_adopted_total"] += 1
            # every env was reset at construction, at level 0: draw their DR, noise and delay again at this level
            self.obs, self.critic_obs = self.env.reset()
            self._velocity_restart[:] = True  # every env starts a new episode: its velocity average restarts
            if self.kin_windows is not None:
                self.kin_windows.reset(np.arange(self.E), None)
        return took

    def init_policy(self, seed: int = 0) -> None:
        """A fresh version-0 policy (tests, benchmarks; a service waits for the learner's weights instead)."""
        with torch.random.fork_rng():
            torch.manual_seed(seed)
            actor = GaussianActor(
                self.env.obs_dim,
                self.A,
                self.cfg.ppo.actor_hidden,
                self.cfg.ppo.activation,
                self.cfg.ppo.init_log_std,
                self.actor_products,
            )
        self.policy = ActorPolicy(actor, RunningMeanStd(self.env.obs_dim, clip=self.cfg.ppo.obs_clip), 0)
        self.sampler = FastSampler(self.policy, self.device)
        self.incarnation = LOCAL_INCARNATION  # chunks must name one (rollout_chunk v2); no learner has this one

    @property
    def version(self) -> int:
        return -1 if self.policy is None else int(self.policy.version)

    @property
    def policy_id(self) -> tuple[int, str] | None:
        """(version, incarnation) of the policy loaded, None before any (services/actor/flow.py)."""
        return None if self.policy is None else (int(self.policy.version), self.incarnation)

    # -----------------------------------------------------------------------------------------------------------
    # Rollout

    def rollout(self, T: int, *, prior: bool = True) -> dict[str, Any]:
        """T control steps of all envs under the current policy -> a ``rollout_chunk`` body (float32 arrays).

        ``prior=False`` leaves r^D out; the caller adds it with ``add_prior_reward`` (the service first sends the
        windows to the discriminator trainer, so D can train even while no reward replica answers yet)."""
        if self.policy is None or self.sampler is None:
            raise RuntimeError("no policy loaded: call load_weights (or init_policy) first")
        t0 = time.perf_counter()
        E, env = self.E, self.env
        Do, Dc, W = env.obs_dim, env.critic_obs_dim, env.K * features.XI_DIM
        obs = np.empty((T, E, Do), np.float32)
        cobs = np.empty((T, E, Dc), np.float32)
        acts = np.empty((T, E, self.A), np.float32)
        logp = np.empty((T, E), np.float32)
        dones = np.empty((T, E), bool)
        timeouts = np.empty((T, E), bool)
        windows = np.empty((T, E, W), np.float32)
        valid = np.empty((T, E), bool)
        timeout_cobs = np.zeros((T, E, Dc), np.float32)
        kin = (
            np.empty((T, E, features.AMP_WINDOW * features.KIN_DIM), np.float32)
            if self.kin_windows is not None
            else None
        )
        kin_valid = np.zeros((T, E), bool)
        terms: dict[str, np.ndarray] = {}
        finished_ret: list[float] = []
        finished_len: list[int] = []
        falls = 0
        q_sum, q_count = 0.0, 0  # tracking quality of the moving commands (the command curriculum's measure)
        q_raw_sum = 0.0  # the same on the instantaneous velocity (the measure before session 10, for comparison)
        n_modes = len(env.command_modes)
        qm_sum, qm_count = np.zeros(n_modes), np.zeros(n_modes, np.int64)  # the same per command mode
        pushes_survived, pushes_failed = 0, 0  # recovery trials decided in this chunk (the push curriculum's measure)
        by_dir = np.zeros((2, 4), np.int64)  # (survived, failed) x perturbations.PUSH_DIRECTIONS of those trials
        free_steps = 0  # env steps outside push-trial windows (the push curriculum's baseline exposure)
        for t in range(T):
            obs[t], cobs[t] = self.obs, self.critic_obs
            a, lp = self.sampler.act(self.obs, self.generator)
            acts[t], logp[t] = a, lp
            valid[t] = env.episode_step >= env.K - 1  # the window after this step holds K real frames
            kin_valid[t] = env.episode_step >= features.AMP_WINDOW - 1  # the same for the (shorter) AMP window
            push_age = env.pushes.steps_since + 1  # at this step, read before a fall's reset forgets the push
            push_dv = np.linalg.norm(env.pushes.last_dv[:, :2], axis=1)
            in_trial = (push_age <= self.push_window_steps) & (push_dv >= self.cfg.env.push_success_min_dv)
            free_steps += int(np.count_nonzero(~in_trial))
            push_dir = env.pushes.direction.copy()  # read before a fall's reset forgets it, as push_age
            r = env.step(a)
            won_m, lost_m = push_outcome_masks(
                push_age,
                r.fell,
                push_dv,
                window_steps=self.push_window_steps,
                min_dv=self.cfg.env.push_success_min_dv,
                timeout=r.timeout,
            )
            pushes_survived, pushes_failed = pushes_survived + int(won_m.sum()), pushes_failed + int(lost_m.sum())
            by_dir += np.stack([np.bincount(push_dir[m & (push_dir >= 0)], minlength=4) for m in (won_m, lost_m)])
            d = env.last  # this step's diagnostics, before resets
            v_s = self.smoothed_velocity.update(
                d["base_linvel_h"][:, :2], d["yaw_rate"], d["command"], self._velocity_restart
            )
            self._velocity_restart = np.array(r.done, bool)  # a reset env's next step starts a new average
            q, moving = tracking_quality(v_s[:, :2], v_s[:, 2], d["command"], self.cfg.env.tracking_sigma)
            q_raw = tracking_quality(
                d["base_linvel_h"][:, :2], d["yaw_rate"], d["command"], self.cfg.env.tracking_sigma
            )[0]
            counted = moving & np.isfinite(q) & np.isfinite(q_raw)  # a non-finite state must not freeze the average
            q_sum += float(q[counted].sum())
            q_raw_sum += float(q_raw[counted].sum())
            q_count += int(counted.sum())
            m_sum, m_count = quality_by_mode(q, d["command_mode"], counted, n_modes)
            qm_sum, qm_count = qm_sum + m_sum, qm_count + m_count
            windows[t] = r.window
            dones[t], timeouts[t] = r.done, r.timeout
            timeout_cobs[t][r.timeout] = r.terminal_critic_obs[r.timeout]
            for name, v in r.reward_terms.items():
                terms.setdefault(name, np.zeros((T, E), np.float32))[t] = v
            if kin is not None and self.kin_windows is not None and r.kin is not None:
                kin[t] = self.kin_windows.push(r.kin)
                if r.done.any():
                    self.kin_windows.reset(np.flatnonzero(r.done), None)
            self.ep_return += sum(r.reward_terms.values())
            self.ep_length += 1
            if r.done.any():
                ids = np.flatnonzero(r.done)
                finished_ret += self.ep_return[ids].tolist()
                finished_len += self.ep_length[ids].tolist()
                falls += int(r.fell.sum())
                self.ep_return[ids] = 0.0
                self.ep_length[ids] = 0
            self.obs, self.critic_obs = r.obs, r.critic_obs
        body: dict[str, Any] = {
            "actor_id": self.actor_id,
            "seq": self.seq,
            "policy_version": self.version,
            "obs": obs,
            "critic_obs": cobs,
            "actions": acts,
            "log_probs": logp,
            "reward_terms": terms,
            "dones": dones,
            "timeouts": timeouts,
            "windows": windows,
            "window_valid": valid,
            "last_obs": self.obs.copy(),
            "last_critic_obs": self.critic_obs.copy(),
        }
        if self.incarnation:  # required: the learner drops chunks of another incarnation (versions restarted)
            body["policy_incarnation"] = self.incarnation
        body["timeout_critic_obs"] = timeout_cobs  # exact time-out bootstrap
        if kin is not None:
            body["kin_windows"] = kin
            self._kin_valid[body["seq"]] = kin_valid  # windows_message of this chunk filters with it
            for seq in [q for q in self._kin_valid if q < body["seq"] - 4]:
                del self._kin_valid[seq]
        if prior:
            self.add_prior_reward(body)
        stats = {"fall_rate": falls / max(1, len(finished_len))} if finished_len else {}
        if finished_len:
            stats |= {"return": float(np.mean(finished_ret)), "length": float(np.mean(finished_len))}
        if self.curriculum is not None:  # the level of this chunk's resets, then the next chunk's
            stats["curriculum_level"] = self.env.level
            # with a push curriculum of its own, the falls it measures (within a push's window) are its business:
            # the perturbation level follows the survival time of the other falls
            own = falls - pushes_failed if self.push_curriculum is not None else falls
            self.env.level = self.curriculum.observe(own, T * E)
            stats["survival_s"] = self.curriculum.survival_s
        if pushes_survived + pushes_failed:
            stats["push_success"] = pushes_survived / (pushes_survived + pushes_failed)
            stats["push_trials"] = float(pushes_survived + pushes_failed)
            for i, (_, name) in enumerate(perturbations.PUSH_DIRECTIONS):  # seen from the robot's heading
                n = int(by_dir[:, i].sum())
                if n:
                    stats[f"push_success_{name}"] = float(by_dir[0, i]) / n
                    stats[f"push_trials_{name}"] = float(n)
        if self.push_curriculum is not None and self.env.push_level is not None:
            stats["push_level"] = self.env.push_level
            ec = self.cfg.env
            largest = perturbations.curriculum_max_dv(
                self.env.push_level, dv_start=ec.push_dv_start, dv_end=ec.push_dv_end
            )
            self.env.push_level = self.push_curriculum.observe(
                # trials are common only once half the pushes are of trial size (U(0, largest) >= min_dv)
                pushes_survived,
                pushes_failed,
                counting=largest >= 2.0 * ec.push_success_min_dv,
                other_falls=falls - pushes_failed,  # the falls outside trial windows
                other_s=free_steps * self.env.dt,
            )
            if self.push_curriculum.window_s > 0.0:
                stats["push_baseline"] = self.push_curriculum.baseline
        if q_count:
            stats["tracking_quality"] = q_sum / q_count
            stats["tracking_quality_instant"] = q_raw_sum / q_count
            for i, name in enumerate(env.command_modes):
                if qm_count[i]:
                    stats[f"mode_quality_{name}"] = float(qm_sum[i] / qm_count[i])
                    stats[f"mode_steps_{name}"] = float(qm_count[i])
        if self.command_curriculum is not None:
            stats["command_modes"] = float(self.command_curriculum.active)
            self._set_command_modes(self.command_curriculum.observe(q_sum, q_count))
        if stats:
            body["episode_stats"] = stats
        if state := self.curriculum_state():  # after this chunk: where a fresh actor goes on from (the learner's)
            body["curriculum"] = state
        self.seq += 1
        dt = time.perf_counter() - t0
        self.counters["chunks_total"] += 1
        self.counters["env_steps_total"] += T * E
        self.counters["episodes_total"] += len(finished_len)
        self.counters["falls_total"] += falls
        self.counters["timeouts_total"] += float(timeouts.sum())
        self.last = {
            "rollout_seconds": dt,
            "env_steps_per_second": T * E / dt,
            "policy_version": self.version,
            **{f"reward/{k}": float(v.mean()) for k, v in terms.items()},
            **{f"episode/{k}": v for k, v in stats.items()},
        }
        return body

    def _prior_valid(self, body: Mapping[str, Any], kinematic: bool) -> np.ndarray:
        """[T, E] where the window r^D scores lies inside one episode: D never trains on padded windows
        (``windows_message``), so its score of one is meaningless; AMP windows have their own (shorter) validity."""
        T, E = np.asarray(body["log_probs"]).shape
        kin_valid = self._kin_valid.get(int(body["seq"])) if kinematic else None
        if kin_valid is not None:
            return kin_valid
        valid = body.get("window_valid")
        return np.ones((T, E), bool) if valid is None else np.asarray(valid, bool)

    def add_prior_reward(self, body: dict[str, Any]) -> None:
        """r^D of every window into ``reward_terms`` under the method's ``reward_term`` (common/methods.py), the
        same way for every method: an adversarial prior (ADP, AMP) asks ``reward_fn`` (and records ``d_version``),
        the cluster prior (the Dynamics Reward baseline, eq. 11) is computed here. r^D = 0 at steps whose window is
        padded (an episode's first frames). Nothing is added without a prior, or without its reward source."""
        term = self.method_spec.reward_term
        if term is None:
            return
        src = body["kin_windows"] if self.kinematic else body["windows"]
        T, E = src.shape[:2]
        flat = src.reshape(T * E, -1)
        if self.method_spec.prior == "cluster" and self.dynamics_model is not None:
            r = np.asarray(self.dynamics_model.reward(flat, commands_from_windows(flat, self.env.K)), np.float32)
        elif self.method_spec.prior == "adversarial" and self.reward_fn is not None:
            r, _d, version = self.reward_fn(flat)
            body["d_version"] = int(version)
        else:
            return
        valid = self._prior_valid(body, self.kinematic)
        body["reward_terms"][term] = np.where(valid, np.asarray(r, np.float32).reshape(T, E), np.float32(0.0))

    def windows_message(self, body: Mapping[str, Any]) -> dict[str, Any]:
        """A ``feature_windows`` body for the discriminator trainer: the chunk's full (unpadded) windows."""
        src = body["kin_windows"] if self.kinematic else body["windows"]
        # AMP windows are AMP_WINDOW (2) frames long, so fewer of an episode's first windows are padded
        kin_valid = self._kin_valid.get(int(body["seq"])) if self.kinematic else None
        valid = np.asarray(body["window_valid"]) if kin_valid is None else kin_valid
        return {
            "actor_id": self.actor_id,
            "seq": int(body["seq"]),
            "policy_version": int(body["policy_version"]),
            "windows": np.ascontiguousarray(src[valid], dtype=np.float32),
        }

    def metrics(self) -> dict[str, float]:
        return {
            **{f"actor/{k}": v for k, v in self.counters.items()},
            **{f"actor/{k}": v for k, v in self.last.items()},
        }

    def close(self) -> None:
        self.env.close()
