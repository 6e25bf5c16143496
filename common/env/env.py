"""Batched G1 locomotion environments of one actor, stepped by ``mujoco.rollout`` (C threads, GIL released).

``step`` is a fixed sequence of named stages, each a method with its own test (tests/test_env_stages.py):
``_actions`` (clip, delay, joint targets) -> ``_physics`` (one rollout call over all E envs for ``substeps``
physics steps, per-env models carrying the domain randomisation) -> ``_frames`` (base and joint quantities of the
end state) -> ``_features`` (foot-force window, contacts, dynamics features and their windows, eq. 8 via
common/prior/features.py) -> ``_terminations`` -> ``_rewards`` -> ``_record`` (diagnostics) -> ``_events``
(command resampling, interval event terms: pushes) -> ``_observe_and_reset`` (observations; done envs are reset,
``StepResult`` carries the terminal critic observation for time-out bootstrapping). Pushes, reset noise and
domain randomisation are event terms (common/env/events.py) that ``cfg.env.events_off`` switches off by name.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import mujoco
import mujoco.rollout
import numpy as np

from common.config import Config
from common.env import actions, dynamics, frames, observations, perturbations, randomisation, rewards, terminations
from common.env import commands as cmd_mod
from common.env.curriculum import SmoothedVelocity, ema_alpha
from common.env.events import EventManager
from common.prior import features
from common.reference.srbd import Gait
from common.robot import model as robot_model
from common.robot import names, pose

_STATE = mujoco.mjtState


@dataclass
class StepResult:
    """One control step of all envs; obs are those after auto-reset (the next step's inputs)."""

    obs: np.ndarray  # [E, Do] actor obs (with noise)
    critic_obs: np.ndarray  # [E, Dc]
    reward_terms: dict[str, np.ndarray]  # 'task/<name>' | 'reg/<name>' -> [E], weighted
    done: np.ndarray  # [E] bool
    timeout: np.ndarray  # [E] bool (done by time-out, bootstrap)
    fell: np.ndarray  # [E] bool
    terminal_critic_obs: np.ndarray  # [E, Dc] critic obs before the reset (valid where done)
    window: np.ndarray  # [E, K*22] dynamics-feature window ending at this step
    kin: np.ndarray | None  # [E, 76] kinematic features (if enabled)


@dataclass(frozen=True)
class StepFeatures:
    """What ``_features`` derives from one control step's sensors, [E, ...] each."""

    f_feet: np.ndarray  # [E, 2, 3] mean floor-on-foot force over the sensor interval, world frame
    contact: np.ndarray  # [E, 2] float 0/1
    z: np.ndarray  # [E, 16] dynamics features (eq. 4)
    xi: np.ndarray  # [E, 22] conditioned features (eq. 6)
    window: np.ndarray  # [E, K*22] the window ending at this step


class G1Env:
    """E G1 envs. ``step(actions [E, A])`` -> StepResult; ``push``, ``reset_envs`` and ``diagnostics`` for eval."""

    def __init__(
        self,
        cfg: Config,
        *,
        num_envs: int | None = None,
        seed: int | None = None,
        randomise: bool = True,
        kinematic: bool = False,
    ) -> None:
        self.cfg, ec = cfg, cfg.env
        self.E = int(num_envs if num_envs is not None else ec.num_envs)
        self.rng = np.random.default_rng(ec.seed if seed is None else seed)
        self.randomise, self.kinematic = randomise, kinematic
        # curriculum level in [0, 1] scaling DR, observation noise, action delay and pushes (common/env/curriculum.py);
        # 1 unless the actor's curriculum sets it
        self.level = 1.0
        self.push_level: float | None = None  # set by a push curriculum of its own (env.push_curriculum)
        self.model0 = robot_model.load_model(cfg.robot)
        self.S = robot_model.substeps(cfg.robot)
        self.dt = cfg.robot.control_dt
        self.idx = names.RobotIndex.from_model(self.model0)
        self.sensors = dynamics.SensorReadout.from_model(self.model0)
        self.active = self.idx.group(ec.active_joints)  # [A] positions within the 29 joints
        self.A = int(self.active.size)
        self.action_scales = actions.model_action_scales(  # [A] rad per unit action, nominal servo figures
            ec.action_scale_mode, ec.action_scale, self.model0, self.idx.actuator[self.active]
        )
        self.noise = observations.noise_levels(self.A, ec.obs_noise)  # [Do]
        self.q_default = pose.standing_joint_targets()  # [29]
        self.settled = robot_model.settle_standing(self.model0)  # [nq] static equilibrium under the servos
        # forces are divided by the nominal model's weight m g (no DR link masses / payload; common/prior/features.py);
        # the SRBD reference divides by its own dataset.mass, required within 5 % of m
        robot_model.check_reference_constants(self.model0, cfg.dataset)
        self.mass, self.gravity = robot_model.total_mass(self.model0), robot_model.gravity(self.model0)
        self.max_steps = int(round(ec.episode_length_s / self.dt))
        m0 = self.model0
        self.models = [copy.copy(m0) for _ in range(self.E)]
        self.nthread = 1 if int(ec.nthread) < 0 else int(ec.nthread)  # -1 (auto) outside adp up: one thread
        self.datas = [mujoco.MjData(m0) for _ in range(max(1, self.nthread))]
        self._scratch = mujoco.MjData(m0)
        self.pool = mujoco.rollout.Rollout(nthread=self.nthread)
        # state layout (mjSTATE_FULLPHYSICS: time, qpos, qvel, act, ...), offsets by spec sizes, not by hand
        self.nstate = mujoco.mj_stateSize(m0, _STATE.mjSTATE_FULLPHYSICS)
        q0 = mujoco.mj_stateSize(m0, _STATE.mjSTATE_TIME)
        v0 = mujoco.mj_stateSize(m0, _STATE.mjSTATE_TIME | _STATE.mjSTATE_QPOS)
        self.qpos_sl, self.qvel_sl = slice(q0, q0 + m0.nq), slice(v0, v0 + m0.nv)
        self.state = np.zeros((self.E, self.nstate))
        self.state_out = np.zeros((self.E, self.S, self.nstate))
        self.sens_out = np.zeros((self.E, self.S, m0.nsensordata))
        self.ctrl = np.zeros((self.E, self.S, m0.nu))
        self.warmstart = np.zeros((self.E, m0.nv))  # explicit zeros: results never depend on thread scheduling
        bq, bd = self.idx.base_qpos, self.idx.base_dof
        self.base_pos = slice(q0 + bq, q0 + bq + 3)
        self.base_quat = slice(q0 + bq + 3, q0 + bq + 7)
        self.base_linvel = slice(v0 + bd, v0 + bd + 3)  # world frame (free joint)
        self.base_angvel = slice(v0 + bd + 3, v0 + bd + 6)  # base frame (free joint)
        self.joint_qpos = q0 + self.idx.qpos  # [29] state columns
        self.joint_qvel = v0 + self.idx.dof
        lo, hi = m0.jnt_range[[names.joint_id(m0, j) for j in names.JOINT_NAMES]].T
        mid, half = (lo + hi) / 2, (hi - lo) / 2
        self.soft_lo, self.soft_hi = mid - ec.soft_limit * half, mid + ec.soft_limit * half
        held = set(names.JOINT_GROUPS["waist"] + names.JOINT_GROUPS["arms"]) | {
            f"{s}_hip_{j}_joint" for s in ("left", "right") for j in ("roll", "yaw")
        }
        self.pose_joints = np.array([i for i, j in enumerate(names.JOINT_NAMES) if j in held])
        self.reward_params = rewards.RewardParams(
            ec.tracking_sigma,
            ec.base_height_target,
            ec.feet_air_time_target,
            ec.gait_contact_speed,
            gait_at_rest=cfg.dataset.stand_steps,
        )
        # gait clock: the TO's walking schedule (dataset.walk_gait), phase = episode time / period mod 1
        self.gait = Gait(*cfg.dataset.walk_gait) if ec.gait_clock else None
        self.weights = {n: float(getattr(ec, n)) for n in (*rewards.TASK_TERMS, *rewards.REG_TERMS)}
        # per-env runtime state
        self.dr = randomisation.DRParams.nominal(self.E, m0.nbody)
        self.kp = np.zeros((self.E, 29))
        self.kv = np.zeros((self.E, 29))
        self.tau_max = np.zeros((self.E, 29))
        self.command_modes, boxes = cmd_mod.command_modes(cfg.dataset)  # every mode sampled unless a curriculum says
        self.commands = cmd_mod.CommandState(
            self.E,
            boxes,
            interval_s=ec.command_resample_s,
            dt=self.dt,
            zero_prob=ec.command_zero_prob,
            deadband=ec.command_deadband,
        )
        self.pushes = perturbations.PushState(self.E)
        # pushes, reset noise, domain randomisation (randomise=False: none of the last)
        self.events = EventManager(ec, self.E, self.dt, randomise=randomise)
        self.hist = np.zeros((ec.action_delay_steps + 1, self.E, self.A))  # [D+1, E, A], newest first
        self.prev_action = np.zeros((self.E, self.A))
        # the policy's input: env.obs_history actor frames, newest first (observations.stack_frame)
        self.obs_hist = np.zeros((ec.obs_history, self.E, observations.actor_obs_dim(self.A)), np.float32)
        self._obs_at = -1  # env_steps when obs_hist last took a frame: a second observe() of a step replaces it
        self._refill = np.ones(self.E, dtype=bool)  # reset since the history last took a frame: fill every slot
        self.episode_step = np.zeros(self.E, dtype=np.int64)
        self.L_prev = np.zeros((self.E, 3))
        self.fresh = np.ones(self.E, dtype=bool)  # no step taken since reset: L-dot := 0
        # force of the previous control step's last physics step (see step(): the force window is aligned with
        # the sensor instant, one physics step before the end of the control step)
        self.f_last_prev = np.zeros((self.E, 2, 3))
        self.air_time = np.zeros((self.E, 2))
        self.stance_time = np.zeros((self.E, 2))
        self.last_contact = np.zeros((self.E, 2), dtype=bool)
        # the velocity the tracking kernels compare with the command: instantaneous, or averaged over
        # env.tracking_smooth_s (restarting at a reset and at a command change, as the curriculum's own average)
        self.track_smooth = (
            SmoothedVelocity(ema_alpha(self.dt, ec.tracking_smooth_s)) if ec.tracking_smooth_s > 0.0 else None
        )
        self._track_restart = np.ones(self.E, dtype=bool)
        self.K = cfg.dataset.window
        self.windows = features.WindowBuffer(self.E, self.K, features.XI_DIM)
        self.env_steps = 0
        self.last: dict[str, np.ndarray] = {}
        self.events.startup(self)
        self.reset()

    # -----------------------------------------------------------------------------------------------------------
    # Reset

    def reset(self) -> tuple[np.ndarray, np.ndarray]:
        """Reset every env; returns (actor obs [E, Do], critic obs [E, Dc])."""
        self.reset_envs(np.arange(self.E))
        return self.observe()

    def reset_envs(self, env_ids: np.ndarray, commands: np.ndarray | None = None) -> None:
        """Reset ``env_ids`` to the standing pose, then the reset event terms (randomisation, pose noise, yaw);
        ``commands`` [n, 3] fixes their commands until their next reset (evaluation), else commands are sampled."""
        ids = np.asarray(env_ids, dtype=np.int64).reshape(-1)
        if ids.size == 0:
            return
        self.state[ids] = 0.0
        self.state[ids, self.qpos_sl] = self.settled  # at rest in the servos' static equilibrium
        self.events.reset(self, ids)
        self._commit_randomisation(ids)
        if commands is None:
            self.commands.resample(self.rng, ids)
        else:
            self.commands.set(ids, commands)
        self.events.rearm(self.rng, ids)
        self.pushes.forget(ids)
        self.hist[:, ids] = 0.0
        self.prev_action[ids] = 0.0
        self.episode_step[ids] = 0
        self.fresh[ids] = True
        self._refill[ids] = True
        self.air_time[ids] = 0.0
        self.stance_time[ids] = 0.0
        self.last_contact[ids] = False
        self._track_restart[ids] = True
        self.windows.reset(ids, None)  # filled with the episode's first frame on the next push

    def _commit_randomisation(self, ids: np.ndarray) -> None:
        """Write ``self.dr`` of ``ids`` into their models (when a term randomises one) and the servo gains the
        torque penalty uses."""
        m0, act = self.model0, self.idx.actuator
        if self.events.writes_models:
            for i in ids:
                randomisation.apply_to_model(
                    self.models[i], m0, self.dr, int(i), torso=self.idx.torso, actuators=act, scratch=self._scratch
                )
        s = self.dr.strength[ids, None]
        self.kp[ids] = m0.actuator_gainprm[act, 0] * self.dr.kp[ids, None] * s
        self.kv[ids] = -m0.actuator_biasprm[act, 2] * self.dr.kd[ids, None] * s
        self.tau_max[ids] = m0.actuator_forcerange[act, 1] * s

    # -----------------------------------------------------------------------------------------------------------
    # Perturbations

    def push(self, env_ids: np.ndarray, dv: np.ndarray) -> None:
        """Deterministic push: add ``dv`` [n, 3] (world frame, m/s) to the base velocity of ``env_ids`` now."""
        ids = np.asarray(env_ids, dtype=np.int64).reshape(-1)
        dv = np.asarray(dv, dtype=np.float64).reshape(ids.size, 3)
        yaw = frames.yaw_of(self.state[ids][:, self.base_quat])  # the heading the push meets
        perturbations.apply_push(self.state[:, self.base_linvel], ids, dv)  # a view: edits the state in place
        self.pushes.record(ids, dv, yaw)

    # -----------------------------------------------------------------------------------------------------------
    # Step

    def step(self, actions: np.ndarray) -> StepResult:
        """Apply actions [E, A] for one control step (``substeps`` physics steps) and auto-reset done envs."""
        a, target = self._actions(actions)
        sens = self._physics(target)
        k = self._frames()
        f = self._features(k, sens)
        term = self._terminations(k)
        terms = self._rewards(k, f, term, a, target, sens)
        self.prev_action = a
        kin = self._kinematic_features(k) if self.kinematic else None
        self._record(k, f, term, kin)
        self._events()
        done = term.done
        obs, cobs, terminal = self._observe_and_reset(k, f, done)
        return StepResult(
            obs=obs,
            critic_obs=cobs,
            reward_terms=terms,
            done=done,
            timeout=term.timeout,
            fell=term.fell,
            terminal_critic_obs=terminal,
            window=f.window,
            kin=kin,
        )

    def _actions(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(clipped actions a [E, A], joint targets [E, 29]): a enters the delay line; each env's servos get the
        action ``dr.delay`` steps old, scaled onto the default pose (inactive joints hold it)."""
        ec = self.cfg.env
        a = np.clip(np.asarray(actions, dtype=np.float64).reshape(self.E, self.A), -ec.action_clip, ec.action_clip)
        self.hist[1:] = self.hist[:-1]
        self.hist[0] = a
        applied = self.hist[self.dr.delay, np.arange(self.E)]  # [E, A]
        target = np.tile(self.q_default, (self.E, 1))  # [E, 29]
        target[:, self.active] += self.action_scales * applied  # q* = q_default + s_j a_j
        return a, target

    def _physics(self, target: np.ndarray) -> np.ndarray:
        """``substeps`` physics steps of every env holding ``target`` [E, 29]; the state becomes the end state.
        Returns the sensordata [E, nsens] of the last substep (computed at its start, MuJoCo's convention);
        ``sens_out`` keeps every substep's."""
        self.ctrl[:, :, self.idx.actuator] = target[:, None, :]
        self.pool.rollout(
            self.models,
            self.datas,
            self.state,
            self.ctrl,
            skip_checks=True,
            nstep=self.S,
            initial_warmstart=self.warmstart,
            state=self.state_out,
            sensordata=self.sens_out,
        )
        self.state[:] = self.state_out[:, -1]
        self.env_steps += self.E
        self.episode_step += 1
        return self.sens_out[:, -1]

    def _features(self, k: dict[str, np.ndarray], sens: np.ndarray) -> StepFeatures:
        """Contacts and dynamics features (eqs. 4-8) of this step, pushed into the windows.

        Sensors are computed before each physics step, so v_com and L_com describe the start of the last substep;
        the forces that moved them there since the previous reading are averaged (``dynamics.force_window``), so
        Delta v_com / dt = g + f / m holds frame to frame as in the SRBD reference (features.py convention)."""
        f_sub = self.sensors.foot_forces(self.sens_out)  # [E, S, 2, 3]
        f_feet = dynamics.force_window(f_sub, self.f_last_prev, self.fresh)  # after a reset: no history
        self.f_last_prev[:] = f_sub[:, -1]
        contact = dynamics.contact_indicator(f_feet, self.cfg.env.contact_force_threshold)  # [E, 2]
        L = sens[:, self.sensors.com_angmom]
        Ldot = dynamics.momentum_rate(L, self.L_prev, self.dt)
        Ldot[self.fresh] = 0.0
        self.L_prev[:] = L
        self.fresh[:] = False
        z, xi = dynamics.dynamics_frame(
            v_com_w=sens[:, self.sensors.com_linvel],
            L_com_w=L,
            Ldot_w=Ldot,
            f_feet_w=f_feet,
            contact=contact,
            yaw=k["yaw"],
            yaw_rate=k["yaw_rate"],
            command=self.commands.command,
            mass=self.mass,
            gravity=self.gravity,
        )
        return StepFeatures(f_feet=f_feet, contact=contact, z=z, xi=xi, window=self.windows.push(xi))

    def _terminations(self, k: dict[str, np.ndarray]) -> terminations.Terminations:
        """The paper's: torso contact in any substep, base height, tilt; time-outs by the episode step."""
        torso_count = self.sens_out[:, :, self.sensors.torso_contact].max(axis=(1, 2))
        return terminations.terminations(
            torso_contact_count=torso_count,
            base_height=k["base_pos"][:, 2],
            gravity_b=k["gravity_b"],
            episode_step=self.episode_step,
            max_episode_steps=self.max_steps,
        )

    def _rewards(
        self,
        k: dict[str, np.ndarray],
        f: StepFeatures,
        term: terminations.Terminations,
        a: np.ndarray,
        target: np.ndarray,
        sens: np.ndarray,
    ) -> dict[str, np.ndarray]:
        """The weighted reward terms of this step; advances the feet's contact-mode timers."""
        in_contact = f.contact > 0.5
        timers = rewards.advance_feet_timers(self.air_time, self.stance_time, self.last_contact, in_contact, self.dt)
        self.air_time, self.stance_time, self.last_contact = timers.air_time, timers.stance_time, in_contact
        # the servo law with this env's randomised gains, clipped at its limit
        tau = np.clip(self.kp * (target - k["joint_pos"]) - self.kv * k["joint_vel"], -self.tau_max, self.tau_max)
        foot_vel = np.stack([sens[:, sl][:, :2] for sl in self.sensors.foot_linvel], axis=1)  # [E, 2, 2]
        track_v = track_w = None
        if self.track_smooth is not None:
            avg = self.track_smooth.update(
                k["base_linvel_h"][:, :2], k["yaw_rate"], self.commands.command, self._track_restart
            )
            self._track_restart[:] = False
            track_v, track_w = avg[:, :2], avg[:, 2]
        rin = rewards.RewardInputs(
            base_linvel_h=k["base_linvel_h"],
            base_angvel_b=k["base_angvel_b"],
            yaw_rate=k["yaw_rate"],
            gravity_b=k["gravity_b"],
            base_height=k["base_pos"][:, 2],
            command=self.commands.command,
            torques=tau,
            joint_vel=k["joint_vel"],
            joint_pos=k["joint_pos"],
            action=a,
            prev_action=self.prev_action,
            soft_lower=self.soft_lo,
            soft_upper=self.soft_hi,
            pose_error=(k["joint_pos"] - self.q_default)[:, self.pose_joints],
            first_contact=timers.first_contact,
            air_time=timers.air_before,
            swing_time=timers.air_time,
            stance_time=timers.stance_time,
            contact=in_contact,
            foot_vel_xy=foot_vel,
            fell=term.fell,
            stance_expected=self.clock_stance(),
            foot_load=f.f_feet[..., 2] / (self.mass * self.gravity),
            clock_on=np.full(self.E, self.gait is not None),
            track_vel_xy=track_v,
            track_yaw_rate=track_w,
        )
        return rewards.weighted_terms(rin, self.reward_params, self.weights)

    def _record(
        self, k: dict[str, np.ndarray], f: StepFeatures, term: terminations.Terminations, kin: np.ndarray | None
    ) -> None:
        """``diagnostics()`` of this step (before pushes and resets)."""
        self.last = {
            "base_linvel_h": k["base_linvel_h"],
            "base_angvel_b": k["base_angvel_b"],
            "roll": k["roll"],
            "pitch": k["pitch"],
            "yaw_rate": k["yaw_rate"],
            "command": self.commands.command.copy(),
            "command_mode": self.commands.mode.copy(),
            "z": f.z,
            "xi": f.xi,
            "contact": f.contact,
            "foot_force_w": f.f_feet,
            "base_height": k["base_pos"][:, 2],
            "fell": term.fell,
            "timeout": term.timeout,
            "torso_contact": term.torso_contact,
            "base_low": term.base_low,
            "tilted": term.tilted,
        }
        if kin is not None:
            self.last["kin"] = kin

    def _events(self) -> None:
        """Between steps: commands resample on their clocks, push ages advance, interval event terms fire."""
        self.commands.tick(self.rng)
        self.pushes.advance()
        self.events.interval(self)

    def _observe_and_reset(
        self, k: dict[str, np.ndarray], f: StepFeatures, done: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(obs, critic obs, terminal critic obs): observations of the end state (after pushes); ``done`` envs are
        reset and observed afresh, their terminal critic obs kept for the time-out bootstrap."""
        obs, cobs = self._observe_frame(contact=f.contact, f_feet=f.f_feet, kin=k)
        terminal = cobs.copy()
        if done.any():
            ids = np.flatnonzero(done)
            self.reset_envs(ids)
            o2, c2 = self._observe_frame()
            obs[ids], cobs[ids] = o2[ids], c2[ids]
        return self._stack(obs), cobs, terminal

    # -----------------------------------------------------------------------------------------------------------
    # Observations and diagnostics

    def _frames(self) -> dict[str, np.ndarray]:
        """Base and joint quantities from the state array (exact at the end of the control step)."""
        st = self.state
        quat = st[:, self.base_quat]
        rot = frames.quat_to_mat(quat)  # [E, 3, 3]
        yaw = frames.yaw_of(quat)
        lin_w = st[:, self.base_linvel]
        ang_b = st[:, self.base_angvel]
        g_b = frames.projected_gravity(rot)
        return {
            "base_pos": st[:, self.base_pos],
            "rot": rot,
            "yaw": yaw,
            "gravity_b": g_b,
            "base_linvel_w": lin_w,
            "base_linvel_h": features.heading_rotate(lin_w, yaw),
            "base_linvel_b": frames.world_to_body(rot, lin_w),
            "base_angvel_b": ang_b,
            "yaw_rate": frames.body_to_world(rot, ang_b)[:, 2],
            "roll": np.arctan2(-g_b[:, 1], -g_b[:, 2]),
            "pitch": np.arcsin(np.clip(g_b[:, 0], -1.0, 1.0)),
            "joint_pos": st[:, self.joint_qpos],
            "joint_vel": st[:, self.joint_qvel],
        }

    def observe(
        self,
        *,
        contact: np.ndarray | None = None,
        f_feet: np.ndarray | None = None,
        kin: dict[str, np.ndarray] | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """(policy obs [E, H Do] with noise, critic obs [E, Dc]) of the current state: the actor frame joins the
        history of the last ``env.obs_history`` frames (newest first; a just-reset env's history is this frame in
        every slot), the critic sees the current noise-free frame. One frame per control step: observing again
        before the next step replaces the newest frame instead of adding one."""
        obs, cobs = self._observe_frame(contact=contact, f_feet=f_feet, kin=kin)
        return self._stack(obs), cobs

    def _stack(self, frame: np.ndarray) -> np.ndarray:
        shift = self._obs_at != self.env_steps
        self.obs_hist = observations.stack_frame(self.obs_hist, frame, self._refill, shift=shift)
        self._obs_at = self.env_steps
        self._refill[:] = False
        return observations.flatten_history(self.obs_hist)

    def _observe_frame(
        self,
        *,
        contact: np.ndarray | None = None,
        f_feet: np.ndarray | None = None,
        kin: dict[str, np.ndarray] | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """(actor frame [E, Do] with noise, critic obs [E, Dc]) of the current state.

        ``kin`` reuses this step's ``_frames`` (valid while only base linear velocities changed since: pushes
        enter the critic's base velocity through a fresh rotation below)."""
        k = self._frames() if kin is None else kin
        if kin is not None:  # pushes may have changed the base velocity after k was computed
            lin_w = self.state[:, self.base_linvel]
            k = {**k, "base_linvel_b": frames.world_to_body(k["rot"], lin_w)}
        clean = observations.actor_obs(
            gyro=k["base_angvel_b"],
            gravity_b=k["gravity_b"],
            joint_pos_rel=k["joint_pos"] - self.q_default,
            joint_vel=k["joint_vel"],
            prev_action=self.prev_action,
            command=self.commands.command,
            clock=self.clock(),
        )
        obs = observations.add_noise(self.rng, clean, self.noise * self.level)
        contact = np.zeros((self.E, 2)) if contact is None else contact
        f_feet = np.zeros((self.E, 2, 3)) if f_feet is None else f_feet
        cobs = observations.critic_obs(
            clean,
            base_linvel_b=k["base_linvel_b"],
            base_height=k["base_pos"][:, 2],
            foot_force_h=features.heading_rotate(f_feet, k["yaw"][:, None]) / (self.mass * self.gravity),
            contact=contact,
            friction=self.dr.friction,
            payload=self.dr.payload,
            gains=np.stack([self.dr.kp, self.dr.kd, self.dr.strength], axis=1),
            push_dv_h=features.heading_rotate(self.pushes.last_dv, k["yaw"]),
            push_age_s=np.minimum(self.pushes.steps_since * self.dt, 10.0),
        )
        return obs.astype(np.float32), cobs.astype(np.float32)

    def clock(self) -> np.ndarray:
        """[E, 2] (sin, cos) of 2 pi x the gait phase at the current episode time; zeros without a clock."""
        if self.gait is None:
            return np.zeros((self.E, 2))
        phase = np.mod(self.episode_step * self.dt / self.gait.period, 1.0)  # [E]
        return np.stack([np.sin(2 * np.pi * phase), np.cos(2 * np.pi * phase)], axis=1)

    def clock_stance(self) -> np.ndarray:
        """[E, 2] bool: the clock's stance feet (L, R) at the current episode time; all False without a clock."""
        if self.gait is None:
            return np.zeros((self.E, 2), dtype=bool)
        return self.gait.contact(self.episode_step * self.dt) > 0.5

    def _kinematic_features(self, k: dict[str, np.ndarray]) -> np.ndarray:
        """AMP features [E, 76]: joints, end effectors (sole sites, wrist_yaw bodies) in the base frame, base twist.

        Same definition as common/reference/kinematic.py; end effectors by forward kinematics of the state at the
        end of the control step (a slow per-env path, only with kinematic=True: the AMP baseline, sensitivity)."""
        sites = [names.site_id(self.model0, s) for s in names.FOOT_SITES]
        hands = [names.body_id(self.model0, f"{s}_wrist_yaw_link") for s in ("left", "right")]
        ee_w = np.zeros((self.E, 4, 3))
        d = self._scratch
        for e in range(self.E):
            d.qpos[:] = self.state[e, self.qpos_sl]
            mujoco.mj_kinematics(self.model0, d)
            ee_w[e, :2] = d.site_xpos[sites]
            ee_w[e, 2:] = d.xpos[hands]
        rel = ee_w - k["base_pos"][:, None, :]
        ee_b = np.einsum("eji,ekj->eki", k["rot"], rel)  # R^T (p - p_base)
        return features.kinematic_features(
            qpos_j=k["joint_pos"],
            qvel_j=k["joint_vel"],
            ee_pos_b=ee_b,
            base_linvel_b=k["base_linvel_b"],
            base_angvel_b=k["base_angvel_b"],
        )

    def diagnostics(self) -> dict[str, np.ndarray]:
        """Per-env quantities of the last step (eval): base_linvel_h, roll, pitch, base_angvel_b, z, xi, kin, ..."""
        return dict(self.last)

    @property
    def obs_dim(self) -> int:
        """Size of the policy input (env.obs_history stacked actor frames)."""
        return observations.policy_obs_dim(self.A, self.obs_hist.shape[0])

    @property
    def critic_obs_dim(self) -> int:
        return observations.critic_obs_dim(self.A)

    def close(self) -> None:
        self.pool.close()
