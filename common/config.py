"""Typed, frozen configuration for every part of the system.

Each part (robot/env, dataset, discriminator, ppo, transport, run, eval) is a frozen dataclass whose fields carry
a one-line doc in the ``doc`` metadata. ``load_config`` starts from the defaults, applies a TOML file, then
``--set section.key=value`` overrides; an unknown key or a value of the wrong type raises ``ConfigError`` naming
the key. Option strings are ``Literal`` types: a value outside the Literal's arguments is a ``ConfigError`` naming
the key, the value and the allowed ones. ``check_config`` then runs the cross-field checks (each error names both
keys) on every whole config that is read (``load_config``, ``config_from_dict``). Decisions: docs/CONTRIBUTING.md.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, TypeVar

from common import methods
from common.methods import MethodName


class ConfigError(ValueError):
    """A config key is unknown, its value has the wrong type or is not an allowed option, or two keys disagree;
    the message names the key(s)."""


# Option strings: one Literal per family, the one definition of its allowed values (the tuples are its arguments,
# for code that checks values arriving other than through the config: wire messages, checkpoints, CLI options).
# Where a role's torch work runs: 'auto' = 'cuda' when torch sees a GPU, else 'cpu' (common/devices.py).
Device = Literal["auto", "cpu", "cuda"]
DEVICES: tuple[str, ...] = typing.get_args(Device)
# bf16 autocast of a role's networks: 'auto' = bf16 when a start-up probe finds it >= 1.2x faster.
Precision = Literal["auto", "fp32", "bf16"]
PRECISIONS: tuple[str, ...] = typing.get_args(Precision)
# Hidden activations: the policy / critic (common.rl.networks' table) and D_phi (a subset).
PolicyActivation = Literal["elu", "relu", "tanh", "selu", "silu"]
DiscActivation = Literal["elu", "relu", "tanh"]
# Push directions in the heading frame (common.eval.protocol.DIRECTIONS holds their unit vectors).
Direction = Literal["+x", "-x", "+y", "-y"]
# Named joint groups of common.robot.names.JOINT_GROUPS.
JointGroup = Literal["legs_waist", "all", "legs", "waist", "arms"]
RobotModel = Literal["g1", "menagerie"]
# Policy action -> joint target offset (common/env/actions.py): one scale for all joints, or per joint by torque.
ActionScaleMode = Literal["uniform", "effort"]
# Largest actor frame (common/env/observations.py: 3 + 3 + 29 + 29 + 29 actions + 3 + 2, every joint driven), for
# the chunk-size bound of env.obs_history; a test holds it to observations.actor_obs_dim(29).
MAX_ACTOR_FRAME = 98
Integrator = Literal["implicitfast", "Euler", "implicit", "RK4"]
Cone = Literal["pyramidal", "elliptic"]
Curriculum = Literal["survival", "off"]
CommandCurriculum = Literal["tracking", "off"]
PushCurriculumMode = Literal["level", "success"]
DiscInput = Literal["dynamics", "kinematic"]
DiscNormaliser = Literal["reference", "pooled"]
UpdateTrigger = Literal["windows", "iteration"]
Schedule = Literal["adaptive", "fixed"]
ZenohMode = Literal["client", "peer", "router"]

SectionT = TypeVar("SectionT")


def doc(text: str, default: Any = dataclasses.MISSING, *, factory: Any = dataclasses.MISSING) -> Any:
    """A dataclass field with a one-line documentation string."""
    meta: dict[str, Any] = {"doc": text}
    if factory is not dataclasses.MISSING:
        return field(default_factory=factory, metadata=meta)
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class RobotConfig:
    """The simulated robot and its environment physics."""

    model: RobotModel = doc(
        "robot description: 'g1' (this project's MJCF) or 'menagerie' (needs mujoco-menagerie)", "g1"
    )
    physics_dt: float = doc("physics step in seconds", 0.005)
    control_dt: float = doc("control period in seconds (50 Hz); substeps = control_dt / physics_dt", 0.02)
    integrator: Integrator = doc(
        "MuJoCo integrator (MJCF keyword): 'implicitfast' (servo damping implicit), 'Euler', 'implicit', 'RK4'",
        "implicitfast",
    )
    cone: Cone = doc("friction cone: 'pyramidal' (faster Newton steps) or 'elliptic'", "pyramidal")
    solver_iterations: int = doc("Newton solver iterations per physics step", 4)
    ls_iterations: int = doc("line-search iterations per Newton iteration", 8)
    foot_friction: float = doc("sliding friction coefficient of the sole boxes (and the pelvis/torso geoms)", 1.0)
    visual_geoms: bool = doc("add massless, non-colliding limb capsules for viewing (cost ~4% of mj_step)", False)
    menagerie_dir: str = doc(
        "unitree_g1 folder of a mujoco_menagerie clone for model='menagerie' ('' = use the mujoco-menagerie package)",
        "",
    )


@dataclass(frozen=True)
class EnvConfig:
    """Batched G1 environments of one actor: commands, rewards, pushes, domain randomisation."""

    num_envs: int = doc("environments per actor process (128: Python overhead < 15 % of physics, bench_actor)", 128)
    episode_length_s: float = doc("episode time-out in seconds", 20.0)
    active_joints: JointGroup = doc(
        "joints the policy drives: 'legs_waist' (15) or 'all' (29); also 'legs', "
        "'waist', 'arms' (common/robot/names.py JOINT_GROUPS)",
        "legs_waist",
    )
    action_scale: float = doc("scale from policy action to joint target offset in rad", 0.25)
    action_scale_mode: ActionScaleMode = doc(
        "uniform: every joint's offset is action_scale * a; effort: action_scale * tau_max / kp * a per joint "
        "(a unit action asks the same share of each motor's limit, mjlab's G1; common/env/actions.py). effort: "
        "0 -> 25 % push success at 1.5 m/s at 30M steps, curriculum level 0.84 against 0.62 (docs/learner.md (i))",
        "effort",
    )
    seed: int = doc("random seed of the environments", 0)
    nthread: int = doc(
        "mujoco.rollout threads stepping this actor's envs: N >= 1, 0 = the calling thread, -1 = auto (adp up: "
        "min(2, cores // actors), so a lone actor on 2 cores also steps physics on the core the learner leaves "
        "idle: +30 % env steps/s, docs/actor.md; elsewhere 1)",
        -1,
    )
    rollout_steps: int = doc("control steps T per rollout chunk (per env)", 24)
    chunks_per_version: int = doc(
        "chunks an actor keeps in flight: sent and not yet reported done in the learner's weights (done_seq; "
        "services/actor/flow.py) (0: ppo.max_policy_lag + 1, so nothing it sends goes stale)",
        0,
    )
    device: Device = doc(
        "actor policy inference: 'cpu', 'cuda' or 'auto' (cuda if torch sees a GPU); cpu by default: "
        "one [num_envs, obs] forward per control step is launch-bound on a GPU (docs/operations.md)",
        "cpu",
    )
    weights_wait_s: float = doc("how long an actor waits for the learner's first policy weights before warning", 30.0)
    action_clip: float = doc("clip of the raw policy action before scaling", 10.0)
    reset_joint_noise: float = doc("uniform +- noise in rad on the joint angles at reset (0: exact pose)", 0.05)
    reset_yaw: bool = doc("random initial yaw at reset", True)
    contact_force_threshold: float = doc("foot contact indicator c = 1 when the normal force exceeds this, N", 10.0)
    # Commands (v_x, v_y, omega_z) in the heading frame: a dataset mode, then uniform in its command grid's box.
    command_resample_s: tuple[float, float] = doc("commands are resampled after U(lo, hi) seconds", (4.0, 8.0))
    command_zero_prob: float = doc("extra probability that a command is zero (the stand mode already gives zeros)", 0.0)
    command_deadband: float = doc("sampled planar speeds / yaw rates below this are set to 0", 0.05)
    # Command curriculum (common/env/curriculum.py CommandCurriculum): the dataset's command modes join one at a
    # time, as the policy tracks the ones it has; pure PPO does not find a step from a command it cannot reach.
    command_curriculum: CommandCurriculum = doc(
        "'tracking' (modes join in command_mode_order as the tracking quality reaches command_curriculum_up) or "
        "'off' (every mode of the dataset from the start)",
        "tracking",
    )
    command_mode_order: tuple[str, ...] = doc(
        "the order in which the dataset's command modes (its '<mode>_commands' fields) join",
        ("stand", "walk", "turn", "lateral", "backward", "run"),
    )
    command_modes_start: int = doc(
        "command modes sampled from the start: the first of command_mode_order that the dataset has (a floor: "
        "a run resumed with a larger value takes the extra modes at once); 3 (stand, walk, turn): a yaw-rate "
        "command that joins at 10M steps, when the actor's lr has fallen to 1.5e-5, was never learned in 20M "
        "more (docs/learner.md (s))",
        3,
    )
    command_curriculum_up: float = doc(
        "the next mode joins when the mean of exp(-(|v_xy error|^2 + yaw-rate error^2) / tracking_sigma) over "
        "moving commands, the velocity averaged over command_curriculum_smooth_s, reaches this (0.5: about a 0.42 "
        "m/s error at sigma 0.25)",
        0.5,
    )
    command_curriculum_hold: int = doc("rollout chunks at least between two modes joining", 50)
    command_curriculum_window_s: float = doc(
        "time constant in s of simulated time of the weighted mean quality that command_curriculum_up compares: "
        "longer than an episode, since every env of an actor starts an episode at once (at start-up, on a resume, "
        "and at each time-out after it while nothing falls) and a fresh episode tracks better before its first "
        "push and command change (adp-e1-seed0: q 0.55-0.60 for the first 5 s after a resume against 0.42-0.45 "
        "settled; docs/learner.md (v)); 0: a decay of 0.9 per chunk, the behaviour before session 20 (4.6 s at "
        "the default chunk), which let the resume at 25.9M add the lateral mode",
        40.0,
    )
    command_curriculum_smooth_s: float = doc(
        "time constant in s of the per-env moving average of the velocity that command_curriculum_up's quality "
        "compares with the command (common/env/curriculum.py SmoothedVelocity): the gait's own yaw and lateral sway "
        "is not a tracking error (0: instantaneous, which held the 30M runs at q 0.15-0.16 and 2 modes)",
        0.5,
    )
    # Curriculum (common/env/curriculum.py): one level in [0, 1] scales DR half-widths, observation noise, the
    # largest action delay and the largest push; it follows the policy's measured survival time (time to a fall).
    curriculum: Curriculum = doc(
        "'survival' (level from 0, driven by the survival time) or 'off' (level 1 throughout)", "survival"
    )
    curriculum_up_s: float = doc(
        "the level rises while the survival time (s) is at least this (18: the episode-length target, so training "
        "never gets harder than a policy that meets it can stand; docs/learner.md (g))",
        18.0,
    )
    curriculum_down_s: float = doc("the level falls while the survival time (s) is below this", 12.0)
    curriculum_step: float = doc("level change per rollout chunk", 0.02)
    # Pushes: instantaneous base velocity impulses dv (paper: Experiments); the max |dv| follows the level.
    push_interval_s: tuple[float, float] = doc("time between pushes ~ U(lo, hi) seconds", (5.0, 10.0))
    push_dv_start: float = doc(
        "max planar push |dv| in m/s at curriculum level 0 (pushes ~ U(0, max); 0 with end: off)", 1.0
    )
    push_dv_end: float = doc("max planar push |dv| in m/s at curriculum level 1", 3.0)
    push_dv_z: float = doc("max vertical push |dv_z| in m/s (0: planar pushes only)", 0.0)
    push_curriculum: PushCurriculumMode = doc(
        "what sets the largest push: 'level' (the survival curriculum's level, with DR and noise) or 'success' (its "
        "own level p, max |dv| = push_dv_start + (push_dv_end - push_dv_start) p, following the fraction of "
        "pushes survived; common/env/curriculum.py PushCurriculum)",
        "success",
    )
    push_success_window_s: float = doc(
        "a push of at least push_success_min_dv is failed by a fall within this many seconds, else survived", 2.0
    )
    push_success_min_dv: float = doc("pushes below this |dv| (m/s) are not counted as recovery trials", 0.25)
    push_success_up: float = doc("the push level rises while at least this fraction of pushes is survived", 0.6)
    push_success_down: float = doc("the push level falls while less than this fraction is survived", 0.45)
    push_curriculum_step: float = doc("push level change per rollout chunk ('success' mode)", 0.005)
    push_success_baseline: bool = doc(
        "'success' mode: the level follows the fraction of pushes survived divided by the chance of getting through "
        "the window without the push (from the fall rate outside push trials; common/env/curriculum.py "
        "baseline_corrected_success), so falls that would have come anyway do not hold the pushes back; false: the "
        "raw fraction (results/adp-pushsucc-seed0)",
        True,
    )
    # Domain randomisation: each a half-width; 0 disables it.
    dr_friction: float = doc("floor/foot friction scale ~ U(1 - x, 1 + x)", 0.3)
    dr_link_mass: float = doc("every link mass (and inertia) scale ~ U(1 - x, 1 + x)", 0.1)
    dr_payload: float = doc("extra torso mass ~ U(-x, x) kg", 2.0)
    dr_com_offset: float = doc("torso CoM offset ~ U(-x, x) m per axis", 0.03)
    dr_kp: float = doc("PD stiffness scale ~ U(1 - x, 1 + x)", 0.1)
    dr_kd: float = doc("PD damping scale ~ U(1 - x, 1 + x)", 0.1)
    dr_motor_strength: float = doc("motor strength (torque and torque limit) scale ~ U(1 - x, 1 + x)", 0.1)
    # Event terms (common/env/events.py): pushes, reset noise and domain randomisation, each switchable by name.
    events_off: tuple[str, ...] = doc(
        "event terms switched off: any of action_delay, dr_friction, dr_link_mass, dr_payload, dr_com_offset, dr_kp, "
        "dr_kd, dr_motor_strength (randomisation), reset_joint_noise, reset_yaw (reset), push (interval); an off "
        "term does nothing and draws no random numbers",
        (),
    )
    obs_noise: float = doc("scale of the per-component uniform observation noise (0: none)", 1.0)
    obs_history: int = doc(
        "actor observation frames the policy sees, newest first (1: the current frame, the paper's actor input; "
        "H > 1 stacks the last H control steps' noisy frames, docs/actor.md)",
        5,
    )
    action_delay_steps: int = doc("action delay ~ U{0..x} control steps per env episode (0: none)", 1)
    # Reward-term weights, one per term of common/env/rewards.py, named as the term (task: r^G, reg: r^R).
    tracking_lin_vel: float = doc(
        "task: exp(-|v_xy,h - v_cmd,xy|^2 / sigma) weight (2: the task outweighs the gait shaping, "
        "docs/learner.md (g))",
        2.0,
    )
    tracking_ang_vel: float = doc("task: exp(-(omega_z - omega_cmd)^2 / sigma) weight", 1.0)
    tracking_sigma: float = doc("kernel width sigma of the tracking terms, (m/s)^2", 0.25)
    tracking_smooth_s: float = doc(
        "time constant in s of the per-env average of (v_x, v_y, omega_z) that the tracking terms compare with the "
        "command (restarting at a reset and a command change, as the command curriculum's average); 0: the "
        "instantaneous velocity. Off until measured on a run: on adp-e2-seed0's 30M policy a 0.5 s average raises "
        "what a turn at the command pays over no turn from 0.10 to 0.50 per step, since the gait's own yaw sway "
        "flattens the instantaneous kernel (docs/learner.md (w))",
        0.0,
    )
    lin_vel_z: float = doc("reg: base vertical velocity^2 weight", -0.5)
    ang_vel_xy: float = doc("reg: base roll/pitch rate^2 weight", -0.05)
    orientation: float = doc("reg: |projected gravity_xy|^2 weight", -2.0)
    base_height: float = doc("reg: (base height - target)^2 weight", -10.0)
    base_height_target: float = doc("target base height in m for the base_height term", 0.76)
    torques: float = doc("reg: sum of joint torques^2 weight", -1e-5)
    joint_vel: float = doc("reg: sum of joint velocities^2 weight", -1e-3)
    action_rate: float = doc("reg: sum of (a_t - a_{t-1})^2 weight", -0.01)
    joint_limits: float = doc("reg: joint positions beyond the soft limit weight", -5.0)
    soft_limit: float = doc("fraction of each joint range inside which joint_limits is 0", 0.9)
    feet_air_time: float = doc(
        "reg: (air time - target) at touch-down, while moving, weight (0: its negative "
        "pay for short steps made standing still the optimum, docs/learner.md)",
        0.0,
    )
    feet_single_stance: float = doc(
        "reg: min(time in the current contact mode, target) while exactly one foot is "
        "down and a motion is commanded, weight (dense pay for stepping)",
        0.0,
    )
    gait_contact: float = doc(
        "reg: mean over feet of the gait clock's score (stance foot: +-1 down / up; swing "
        "foot: 1 - 4 x its share of the weight, clipped to [-1, 1]) while a motion is "
        "commanded, weight",
        1.5,
    )
    gait_contact_speed: float = doc(
        "gait_contact also scores the clock while the base's planar speed exceeds this many m/s, whatever the "
        "command, so that a push at a standing command pays for a recovery step (0: off, the commanded motion only; "
        "docs/learner.md (n))",
        0.0,
    )
    gait_clock: bool = doc(
        "a gait clock runs in every env: phase = t / period mod 1 with the dataset's walking gait "
        "(dataset.walk_gait, the TO's own schedule); (sin, cos) of 2 pi phase join the actor obs "
        "(zeros when off) and gait_contact compares the contacts with it",
        True,
    )
    feet_air_time_target: float = doc("target swing time in s of feet_air_time; the cap of feet_single_stance", 0.4)
    feet_slip: float = doc("reg: planar foot speed^2 while in contact weight", -0.1)
    pose_deviation: float = doc("reg: |q - q_default|^2 of hip roll/yaw, waist and arms weight", -0.1)
    termination: float = doc("reg: penalty on a fall (not on a time-out) weight", -10.0)
    alive: float = doc(
        "reg: 1 per step not ended by a fall, weight (0.5 kept early totals above the clip; 0.2: a fall costs less, "
        "so a first step is worth trying, docs/learner.md (f))",
        0.2,
    )


@dataclass(frozen=True)
class DatasetConfig:
    """SRBD trajectory optimisation and the reference dynamics-feature windows (D_dyn)."""

    window: int = doc("window length K in control steps of the dynamics windows (reference, actors and D alike)", 8)
    mass: float = doc(
        "SRBD model mass m in kg of the TO and of the reference's f / (m g); rollouts divide by the "
        "robot model's nominal mass (33.341 kg, 'g1'), which the env requires within 5 % of this",
        33.34,
    )
    gravity: float = doc("gravitational acceleration in m/s^2 of the TO (the env requires the model's, 9.81)", 9.81)
    dt: float = doc("knot spacing of the TO in seconds: the control step, must equal robot.control_dt", 0.02)
    com_height: float = doc("nominal SRBD CoM height h in m (G1 pelvis 0.793 m, CoM about 0.09 m below)", 0.70)
    mu: float = doc("friction coefficient of the 8-face friction pyramid (inscribed in the cone)", 0.7)
    f_max: float = doc("F_max of eq. (3): largest normal force per foot in N", 1000.0)
    stance_width: float = doc("nominal lateral foot separation of the foothold schedule in m", 0.22)
    min_stance_width: float = doc("least lateral separation of consecutive footholds while side-stepping, m", 0.16)
    swing_height: float = doc("apex of the swing-foot path in m (stored only; swing feet carry no force)", 0.08)
    q_v: float = doc("Q_v: weight of the heading-frame planar velocity error", 10.0)
    q_L: float = doc("Q_L: weight of the centroidal angular momentum", 0.3)
    r_f: float = doc("R_f: weight of the contact forces, on f / (m g)", 0.05)
    q_z: float = doc("addition to eq. (3): weight of the CoM height error (p_z - h)^2", 200.0)
    q_vz: float = doc("addition to eq. (3): weight of the vertical CoM velocity", 5.0)
    run_q_z: float = doc("CoM height weight for the running mode (lower: running needs vertical excursion)", 50.0)
    run_q_vz: float = doc("vertical CoM velocity weight for the running mode", 1.0)
    max_iter: int = doc("IPOPT iteration limit per solve (a solve that hits it is reported failed)", 500)
    walk_gait: tuple[float, float] = doc("walking gait (period s, duty factor)", (0.8, 0.6))
    run_gait: tuple[float, float] = doc("running gait (period s, duty factor < 0.5: flight phase)", (0.6, 0.35))
    turn_gait: tuple[float, float] = doc("turning gait (period s, duty factor)", (0.8, 0.6))
    lateral_gait: tuple[float, float] = doc("lateral stepping gait (period s, duty factor)", (0.8, 0.6))
    backward_gait: tuple[float, float] = doc("backward walking gait (period s, duty factor)", (0.8, 0.6))
    stand_commands: tuple[tuple[float, float, float], ...] = doc(
        "standing commands (v_x, v_y, omega_z)", ((0.0, 0.0, 0.0),)
    )
    stand_steps: bool = doc(
        "the stand mode: false, quiet stance on both feet; true, stepping in place on the walking gait "
        "(dataset.walk_gait): its references step, and the env's gait_contact scores the clock at a zero command "
        "too, for every method, so a push meets a robot that is already stepping (docs/learner.md (o))",
        True,
    )
    walk_commands: tuple[tuple[float, float, float], ...] = doc(
        "forward walking commands (v_x, v_y, omega_z)",
        (
            (0.3, 0.0, 0.0),
            (0.5, 0.0, 0.0),
            (0.7, 0.0, 0.0),
            (0.9, 0.0, 0.0),
            (1.1, 0.0, 0.0),
            (0.5, 0.15, 0.0),
            (0.5, -0.15, 0.0),
        ),
    )
    run_commands: tuple[tuple[float, float, float], ...] = doc(
        "running commands (v_x, v_y, omega_z)", ((1.5, 0.0, 0.0), (1.8, 0.0, 0.0), (2.1, 0.0, 0.0), (2.4, 0.0, 0.0))
    )
    turn_commands: tuple[tuple[float, float, float], ...] = doc(
        "turning commands (v_x, v_y, omega_z)",
        ((0.0, 0.0, 0.5), (0.0, 0.0, -0.5), (0.0, 0.0, 1.0), (0.0, 0.0, -1.0), (0.5, 0.0, 0.5), (0.5, 0.0, -0.5)),
    )
    lateral_commands: tuple[tuple[float, float, float], ...] = doc(
        "lateral stepping commands (v_x, v_y, omega_z)",
        ((0.0, 0.2, 0.0), (0.0, -0.2, 0.0), (0.0, 0.4, 0.0), (0.0, -0.4, 0.0)),
    )
    backward_commands: tuple[tuple[float, float, float], ...] = doc(
        "backward walking commands (v_x, v_y, omega_z)", ((-0.2, 0.0, 0.0), (-0.4, 0.0, 0.0), (-0.6, 0.0, 0.0))
    )
    horizon_periods: float = doc("TO horizon in gait periods (standing: stand_horizon_s)", 4.0)
    stand_horizon_s: float = doc("TO horizon of the standing mode in s", 2.0)
    cut_start_periods: float = doc("start transient cut from each trajectory, in gait periods", 1.0)
    cut_end_periods: float = doc("end effect cut from each trajectory, in gait periods", 0.5)
    quick_horizon_periods: float = doc("horizon of --quick builds (first command of each mode only)", 3.0)
    workers: int = doc("parallel solver processes of a build", 2)
    std_floor: float = doc("floor of the normaliser std (binary / constant window dims)", 1e-2)
    max_batch: int = doc("largest number of windows the dataset service returns per query", 65536)
    dir: str = doc("dataset directory the service loads (written by 'adp dataset build --out DIR')", "data/dataset")


@dataclass(frozen=True)
class DiscriminatorConfig:
    """The least-squares dynamics discriminator D_phi and its reward server."""

    device: Device = doc(
        "where the D trainer and the reward replicas run D: 'auto' (cuda if torch sees a GPU), 'cpu' "
        "or 'cuda'; published weights are CPU numpy arrays either way",
        "auto",
    )
    hidden: tuple[int, ...] = doc("hidden layer sizes of the discriminator MLP", (1024, 512))
    lambda_gp: float = doc("gradient-penalty weight lambda_gp on reference windows (AMP_for_hardware: 10)", 10.0)
    reward_scale: float = doc("ADP reward scale c_D", 1.0)
    activation: DiscActivation = doc("hidden activation of D_phi: 'elu', 'relu' or 'tanh'", "elu")
    input: DiscInput = doc("window features D sees: 'dynamics' (ADP) or 'kinematic' (the AMP baseline)", "dynamics")
    drop_groups: tuple[str, ...] = doc("feature groups removed from D's input (ablations), e.g. ['momentum']", ())
    std_floor: float = doc("lower bound on the normaliser std of each window dimension", 1e-2)
    normaliser: DiscNormaliser = doc(
        "statistics D normalises its input by: 'pooled' (running mean / std of every reference and policy window "
        "it trains on, AMP practice) or 'reference' (the dataset's, fixed); with 'reference' a walking policy's "
        "limb momentum lies 10-400 reference sds out and r^D vanishes (docs/learner.md (c))",
        "pooled",
    )
    input_clip: float = doc("clip normalised inputs to +-this (0: no clipping)", 10.0)
    symmetry_augment: bool = doc(
        "add the left-right mirror of every reference and policy window of a D batch (common/env/symmetry.py)",
        True,
    )
    lr: float = doc("Adam learning rate of D_phi", 5e-5)
    weight_decay: float = doc("Adam weight decay (L2) of D_phi's hidden layers", 1e-3)
    head_weight_decay: float = doc("Adam weight decay (L2) of D_phi's output layer (logit regularisation)", 1e-1)
    input_noise: float = doc("std of Gaussian instance noise added to D's normalised inputs while it trains", 0.05)
    precision: Precision = doc(
        "D trainer and reward replicas: 'auto' (bf16 autocast when a start-up probe finds it >= "
        "1.2x faster), 'fp32' or 'bf16'; parameters, Adam and losses stay fp32",
        "auto",
    )
    max_grad_norm: float = doc("gradient-norm clip of D_phi updates (0: no clipping)", 0.0)
    batch_size: int = doc("reference and policy windows per D update (each)", 512)
    replay_capacity: int = doc(
        "capacity of the policy-window replay buffer B_pi (windows; older policies too)", 500_000
    )
    min_policy_windows: int = doc("policy windows in B_pi before the first D update", 2048)
    update_trigger: UpdateTrigger = doc(
        "when D trains: 'windows' (every windows_per_update new windows) or 'iteration'", "windows"
    )
    windows_per_update: int = doc("new policy windows that trigger one round of D updates ('windows' trigger)", 4096)
    updates_per_round: int = doc("D optimiser steps per round", 2)
    reference_cache: int = doc("reference windows fetched from the dataset service at start and cached", 100_000)
    reference_chunk: int = doc("reference windows per dataset query while filling the cache", 8192)
    max_reward_batch: int = doc("largest batch of windows one reward query may carry", 65_536)
    replicas: int = doc("reward replicas the launcher starts (more can join or leave at any time)", 1)
    reward_retries: int = doc("replicas a RewardClient tries before a reward query fails", 3)
    dr_tau: float = doc("Dynamics Reward baseline (eq. 11): temperature tau (reference windows: median r ~ 0.5)", 1e-3)
    dr_sigma_rel_floor: float = doc(
        "Dynamics Reward: floor of each cluster's sigma_k as a fraction of the pooled "
        "per-dimension std (near-constant dims otherwise make eq. 11 underflow)",
        0.25,
    )
    dr_sigma_cmd: tuple[float, float, float] = doc(
        "Dynamics Reward baseline: command scale sigma_cmd of w_k", (0.3, 0.3, 0.3)
    )


@dataclass(frozen=True)
class PPOConfig:
    """Asymmetric actor-critic PPO of the learner."""

    method: MethodName = doc(
        f"training method, one of {' | '.join(methods.NAMES)} (common/methods.py: what each needs)", "adp"
    )
    device: Device = doc(
        "where the learner's networks, optimisers and PPO batches live: 'auto' (cuda if torch sees a "
        "GPU), 'cpu' or 'cuda'; weights are published as CPU numpy arrays, checkpoints load on any "
        "device",
        "auto",
    )
    gamma: float = doc("discount factor", 0.99)
    lam: float = doc("GAE lambda", 0.95)
    actor_hidden: tuple[int, ...] = doc("hidden layer sizes of the Gaussian actor MLP", (512, 256, 128))
    critic_hidden: tuple[int, ...] = doc("hidden layer sizes of the critic MLP (privileged obs)", (512, 256, 128))
    activation: PolicyActivation = doc("hidden activation of actor and critic: elu | relu | tanh | selu | silu", "elu")
    init_log_std: float = doc(
        "initial log-std of the actor's Gaussian (ln 0.5; sigma 1 makes the regularisation "
        "outweigh the task reward, docs/learner.md)",
        -0.693,
    )
    clip_ratio: float = doc("PPO surrogate clip epsilon", 0.2)
    value_clip: float = doc("clip of the value change around the rollout value (<= 0 disables)", 0.2)
    value_loss_coef: float = doc("weight of the value loss", 1.0)
    entropy_coef: float = doc(
        "weight of the entropy bonus (0.01, rsl_rl's, made sigma grow here: docs/learner.md)", 0.002
    )
    learning_rate: float = doc("actor Adam learning rate (initial value under the adaptive schedule)", 1e-3)
    critic_learning_rate: float = doc("critic Adam learning rate, fixed (0: the actor's)", 1e-3)
    kl_early_stop: float = doc(
        "the actor stops stepping for the rest of an update once its KL passes this x "
        "desired_kl (the critic goes on; 0: never)",
        2.0,
    )
    precision: Precision = doc(
        "PPO forward/backward: 'auto' (bf16 autocast when a start-up probe finds it >= 1.2x "
        "faster on this device), 'fp32' or 'bf16'; weights, Adam, losses and GAE stay fp32",
        "auto",
    )
    schedule: Schedule = doc(
        "actor learning-rate schedule: 'adaptive' (the KL of each whole update drives it) or 'fixed'", "adaptive"
    )
    symmetry_augment: bool = doc(
        "train each batch on its samples and their left-right mirrors (common/env/symmetry.py: observations, "
        "actions, same advantages and behaviour log-probs; the normalisers see both); doubles the update's work",
        True,
    )
    desired_kl: float = doc("target KL of the adaptive schedule", 0.01)
    lr_min: float = doc("lower bound of the adaptive learning rate", 1e-5)
    lr_max: float = doc("upper bound of the adaptive learning rate", 1e-2)
    num_epochs: int = doc(
        "PPO epochs per update (1 since session 19, 2 in sessions 17-18, 5 before: later epochs re-fit the same "
        "noise-dominated batch; adp-e1-seed0 is ahead of adp-e2-seed0 per env step on push recovery at 4-7M, at "
        "2x its lr and half its update time, docs/learner.md (t))",
        1,
    )
    num_minibatches: int = doc("mini-batches per epoch", 4)
    max_grad_norm: float = doc("global gradient-norm clip", 1.0)
    normalize_advantage: bool = doc("normalise advantages to zero mean, unit std over the batch", True)
    obs_clip: float = doc("clip of normalised observations (actor and critic)", 10.0)
    obs_norm_known: bool = doc(
        "normalise the inputs whose law the config fixes (the command in every actor frame and the critic; the "
        "critic's friction, payload and gains) with that law's mean and variance at the curriculum's end "
        "(common/env/obs_stats.py), not with running statistics: an input a curriculum holds constant (the "
        "yaw-rate command until the turn mode joins) is otherwise divided by the std floor and sits on the clip "
        "when it starts to vary. Off until a run measures it: in a probe from one checkpoint the clipped input "
        "learned to turn faster, not slower (docs/learner.md (r))",
        False,
    )
    command_clock_inputs: bool = doc(
        "append omega_cmd * sin and omega_cmd * cos of the gait clock (the newest frame's, both normalised) to the "
        "policy's input, their first-layer weights starting at 0 (networks.GaussianActor products): the turn the "
        "robot can make is a hip-yaw swing phase-locked to the clock with an amplitude set by the yaw-rate "
        "command, a product the policy never learned to build from the two inputs (docs/learner.md (s))",
        True,
    )
    max_policy_lag: int = doc("drop rollout chunks produced more than this many versions ago (0: synchronous)", 1)
    max_queue_chunks: int = doc("bound of the learner's chunk queue; the oldest chunk is dropped when full", 64)
    chunks_per_update: int = doc(
        "rollout chunks gathered into one PPO batch (0: auto = one per live actor, "
        "counted by liveliness before each update; docs/learner.md)",
        0,
    )
    max_nonfinite_in_row: int = doc("consecutive skipped (NaN/Inf) mini-batch updates that stop training", 10)
    num_threads: int = doc(
        "torch.set_num_threads for the learner (0: leave torch's default); 2: +13 % env steps/s in a 2-core training "
        "run with symmetry augmentation, whose update is twice the work (README, Performance)",
        2,
    )
    checkpoint_every: int = doc("save a checkpoint every this many updates (0: only at exit)", 50)
    keep_checkpoints: int = doc("checkpoints kept in the run directory (oldest removed)", 5)
    republish_s: float = doc("re-publish the current policy weights this often while idle (joining actors)", 2.0)
    max_abs_reward: float = doc(
        "a rollout chunk with a reward term (the prior term too) beyond +-this is rejected", 1e4
    )
    max_abs_obs: float = doc("a rollout chunk with an (critic) observation or action beyond +-this is rejected", 1e6)
    max_abs_log_prob: float = doc("a rollout chunk with a behaviour log-prob beyond +-this is rejected", 1e4)


@dataclass(frozen=True)
class RewardConfig:
    """Top-level weights of the total reward r = w_G r^G + w_D r^D + w_R r^R (paper eq. 1)."""

    w_G: float = doc("weight w_G of the task reward r^G (sum of 'task/*' terms)", 1.0)
    w_D: float = doc(
        "weight w_D of the prior reward r^D (the method's prior term); 0 for a method without a prior", 1.0
    )
    w_R: float = doc("weight w_R of the regularisation reward r^R (sum of 'reg/*' terms)", 1.0)
    only_positive: bool = doc(
        "clip each step's total at 0 before adding the fall penalty (legged_gym's "
        "only_positive_rewards): otherwise a negative per-step sum teaches falling early",
        True,
    )


@dataclass(frozen=True)
class TransportConfig:
    """Zenoh sessions and the wire-format limits."""

    mode: ZenohMode = doc("zenoh session mode: 'client', 'peer' or 'router'", "client")
    connect: tuple[str, ...] = doc("zenoh endpoints to connect to", ("tcp/127.0.0.1:7447",))
    listen: tuple[str, ...] = doc("zenoh endpoints to listen on (router mode)", ("tcp/127.0.0.1:7447",))
    multicast_scouting: bool = doc("enable zenoh multicast scouting (off: explicit endpoints only)", False)
    query_timeout_s: float = doc("timeout of a zenoh query in seconds", 10.0)
    max_message_bytes: int = doc("largest accepted wire message in bytes", 64 * 1024 * 1024)
    max_str_len: int = doc("msgpack unpack limit: longest string in bytes", 1024 * 1024)
    max_bin_len: int = doc("msgpack unpack limit: longest binary blob in bytes", 64 * 1024 * 1024)
    max_array_len: int = doc("msgpack unpack limit: most items in one msgpack list", 1_000_000)
    max_map_len: int = doc("msgpack unpack limit: most entries in one msgpack map", 100_000)
    max_ext_len: int = doc("msgpack unpack limit: largest ext payload (one numpy array) in bytes", 64 * 1024 * 1024)
    embedded_router: bool = doc("adp starts a zenoh router in-process on `listen` (single-machine default)", True)
    queue_size: int = doc("bounded queue length of each subscriber / queryable wrapper (overflow drops)", 64)
    max_queue_bytes: int = doc(
        "most wire bytes of messages one subscriber holds queued; beyond it the oldest are dropped and counted "
        "(at least max_message_bytes; 64 default rollout chunks are ~0.6 GiB)",
        1024 * 1024 * 1024,
    )
    credentials_dir: str = doc(
        "mutual TLS + access control: directory with ca.pem and <identity>.pem/.key "
        "(`adp certs init`); endpoints must then be tls/; '' = plain TCP, no "
        "authentication (tests, a trusted single host)",
        "",
    )


@dataclass(frozen=True)
class RunConfig:
    """One training run: budget, output directory, metrics."""

    out_dir: str = doc("directory under which run directories are created", "runs")
    seed: int = doc("global random seed", 0)
    total_steps: int = doc(
        "environment steps after which training stops (at today's defaults 10-40 min of adp up on 2 cores, "
        "by the CPU: README, Figures)",
        1_000_000,
    )
    metrics_host: str = doc(
        "address every service's /metrics HTTP endpoint binds to (loopback: only this host "
        "can scrape; compose sets 0.0.0.0 on its internal network)",
        "127.0.0.1",
    )
    tensorboard: bool = doc(
        "the learner also writes every metrics.jsonl scalar as TensorBoard event files in "
        "<run dir>/tensorboard (needs the tensorboard package: pip install 'adp[tensorboard]')",
        False,
    )
    eval_every_steps: float = doc(
        "adp up also runs `adp eval progress` beside training at the lowest CPU priority: the push protocol on a "
        "checkpoint every this many env steps, drawn in <run dir>/eval_progress/progress.png (0: off; "
        "docs/evaluation.md)",
        0.0,
    )


@dataclass(frozen=True)
class StackConfig:
    """The ``adp up`` supervisor: admin limits and restarts of crashed children (docs/operations.md)."""

    max_actors: int = doc("most actor processes `adp scale actor N` may ask for (each takes about one core)", 16)
    max_restarts: int = doc("restarts of one crashed actor / reward replica in a row before it is left down", 5)
    restart_backoff_s: float = doc(
        "wait before the first restart of a crashed child; doubles per restart in a row", 1.0
    )
    restart_backoff_max_s: float = doc("longest wait between restarts of a crash-looping child, in s", 30.0)
    restart_reset_s: float = doc("a child that ran this long before crashing starts its restart count afresh, s", 60.0)


PROGRESS_TRACK_SETTLE_S = 1.0  # seconds of each progress-tracking command left out (the gait settles)


@dataclass(frozen=True)
class EvalConfig:
    """The push-recovery evaluation protocol and the sensitivity analysis."""

    trials: int = doc("trials per (direction, magnitude) cell; the paper uses 32", 32)
    seed: int = doc("random seed of the evaluation", 0)
    directions: tuple[Direction, ...] = doc(
        "push directions in the heading frame: '+x', '-x', '+y', '-y'", ("+x", "-x", "+y", "-y")
    )
    dv_sweep: tuple[float, ...] = doc(
        "push magnitudes of the J80 sweep in m/s (paper: 1.5..4.5 step 0.5)", (1.5, 2.0, 2.5, 3.0, 3.5, 4.0, 4.5)
    )
    dv_unified: float = doc("the unified push magnitude of Table I / Fig. 4 / Table II in m/s", 3.0)
    command: tuple[float, float, float] = doc(
        "walking command [v_x, v_y, omega_z] during the protocol", (0.5, 0.0, 0.0)
    )
    push_time_s: float = doc("time after reset at which the impulse is applied, in s", 2.0)
    push_time_spread_s: float = doc(
        "trial t of a cell's n is pushed (t + 0.5) / n x this later than push_time_s, so a cell's trials cover "
        "this span of gait phases (0.8: one period of dataset.walk_gait; 0: every trial at push_time_s, one phase "
        "of the gait clock, which made +y and -y differ by 60 points; docs/evaluation.md)",
        0.8,
    )
    post_window_s: float = doc("post-push window in s (success = no termination inside it)", 10.0)
    vel_threshold_mps: float = doc("recovery threshold on the planar velocity error, m/s", 0.3)
    att_threshold_deg: float = doc("recovery threshold on the base tilt (attitude error), degrees", 5.0)
    smooth_s: float = doc("trailing moving-average window applied before the recovery thresholds, s", 0.2)
    penalty_recovery_s: float = doc("recovery time assigned to a fallen trial, s", 11.0)
    penalty_vel_mps: float = doc("RMS velocity error assigned to a fallen trial, m/s", 3.0)
    mass: float = doc("robot mass m in kg for J = m dv (0: use the model's total mass)", 0.0)
    randomise: bool = doc("domain randomisation during evaluation (the PD stand needs it off to stand)", True)
    workers: int = doc("parallel evaluation processes", 2)
    envs_per_worker: int = doc("batched environments per evaluation process", 32)
    plot_pre_s: float = doc("pre-push span shown in the Fig. 4 / Fig. 5 plots, s", 0.5)
    plot_post_s: float = doc("post-push span shown in the Fig. 4 / Fig. 5 plots, s", 3.0)
    sens_pre_s: float = doc("pre-push window of the sensitivity baseline and separability AUC, s", 1.0)
    sens_post_s: float = doc("post-push window of peak, rise time, AUC and separability AUC, s", 1.0)
    sens_direction: Direction = doc("push direction of the sensitivity analysis (paper: lateral)", "+y")
    sens_min_baseline: float = doc("floor of the pre-push mean deviation that divides d(t) (z-score units)", 0.1)
    dataset_dir: str = doc("reference dataset directory for d_dyn stats ('' = stats from the run's checkpoint)", "")
    out_dir: str = doc("directory for the evaluation outputs (JSON, Markdown, PNG)", "eval")
    progress_track_commands: tuple[tuple[float, float, float], ...] = doc(
        "commands (v_x, v_y, omega_z) each `adp eval progress` point also holds, nominal and without pushes, to "
        "record the velocity reached as training goes (walking, and whether it turns); empty: push trials only",
        ((0.5, 0.0, 0.0), (0.0, 0.0, 0.5), (0.0, 0.0, -0.5)),
    )
    progress_track_envs: int = doc("envs per command of a progress point's tracking (`adp eval track` cells)", 8)
    progress_track_s: float = doc("seconds each progress-tracking command is held (the first second left out)", 6.0)


@dataclass(frozen=True)
class Config:
    """The whole system's configuration, one section per part."""

    robot: RobotConfig = doc("robot model and physics", factory=RobotConfig)
    env: EnvConfig = doc("actor environments", factory=EnvConfig)
    dataset: DatasetConfig = doc("reference dataset", factory=DatasetConfig)
    discriminator: DiscriminatorConfig = doc("discriminator", factory=DiscriminatorConfig)
    ppo: PPOConfig = doc("learner PPO", factory=PPOConfig)
    reward: RewardConfig = doc("total-reward composition (eq. 1)", factory=RewardConfig)
    transport: TransportConfig = doc("zenoh transport", factory=TransportConfig)
    run: RunConfig = doc("training run", factory=RunConfig)
    stack: StackConfig = doc("the adp up supervisor", factory=StackConfig)
    eval: EvalConfig = doc("evaluation", factory=EvalConfig)


# ---------------------------------------------------------------------------------------------------------------
# Loading, overriding, validating


def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _coerce(value: Any, tp: Any, key: str) -> Any:
    """Check ``value`` against annotation ``tp`` (ints widen to floats, lists become tuples)."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin is typing.Literal:
        if any(type(value) is type(a) and value == a for a in args):
            return value
        raise ConfigError(f"config key '{key}': {value!r} is not one of {list(args)}")
    if origin in (typing.Union, types.UnionType):
        errors = []
        for arg in args:
            if arg is type(None) and value is None:
                return None
            try:
                return _coerce(value, arg, key)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(f"config key '{key}': {value!r} matches none of {tp}")
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"config key '{key}': expected a list, got {type(value).__name__} {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{key}[{i}]") for i, v in enumerate(value))
        if len(args) != len(value):
            raise ConfigError(f"config key '{key}': expected {len(args)} items, got {len(value)}")
        return tuple(_coerce(v, a, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args, strict=True)))
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise ConfigError(f"config key '{key}': expected a table, got {type(value).__name__}")
        return _build(tp, value, key)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"config key '{key}': expected bool, got {type(value).__name__} {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"config key '{key}': expected int, got {type(value).__name__} {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"config key '{key}': expected float, got {type(value).__name__} {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"config key '{key}': expected str, got {type(value).__name__} {value!r}")
        return value
    raise ConfigError(f"config key '{key}': unsupported type {tp}")


def _build(cls: type, table: dict[str, Any], prefix: str = "", base: Any = None) -> Any:
    """Instantiate dataclass ``cls`` from a (possibly partial) table over ``base`` (or the defaults)."""
    hints = _hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    for k in table:
        if k not in names:
            full = f"{prefix}.{k}" if prefix else k
            raise ConfigError(f"unknown config key '{full}' (known in '{prefix or 'top level'}': {sorted(names)})")
    current = base if base is not None else cls()
    values: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        full = f"{prefix}.{f.name}" if prefix else f.name
        if f.name not in table:
            continue
        tp = hints[f.name]
        if isinstance(tp, type) and dataclasses.is_dataclass(tp) and isinstance(table[f.name], dict):
            values[f.name] = _build(tp, table[f.name], full, getattr(current, f.name))
        else:
            values[f.name] = _coerce(table[f.name], tp, full)
    return dataclasses.replace(current, **values)


def pushes_off(e: EnvConfig) -> bool:
    """No training pushes: the push event switched off, or both push bounds 0 (the push curriculum then idles)."""
    return "push" in e.events_off or max(e.push_dv_start, e.push_dv_end) <= 0.0


def substeps_of(control_dt: float, physics_dt: float) -> int | None:
    """Physics steps per control step, control_dt / physics_dt; None unless it is a whole number >= 1."""
    n = round(control_dt / physics_dt) if physics_dt > 0.0 else 0
    return n if n >= 1 and abs(n * physics_dt - control_dt) <= 1e-9 else None


def check_config(cfg: Config) -> Config:
    """The cross-field checks of a whole config; returns it, or raises ConfigError naming both keys.

    Each pair is one whose disagreement otherwise shows up late or silently (docs/CONTRIBUTING.md, Config)."""
    r, d, e, disc, ppo = cfg.robot, cfg.dataset, cfg.env, cfg.discriminator, cfg.ppo
    if not cfg.run.eval_every_steps >= 0.0:  # also refuses NaN
        raise ConfigError(f"config key 'run.eval_every_steps' ({cfg.run.eval_every_steps}): must be >= 0 (0: off)")
    if not (0.0 < r.physics_dt <= r.control_dt < math.inf):  # first: the checks below divide by them
        raise ConfigError(
            f"config keys 'robot.control_dt' ({r.control_dt}) and 'robot.physics_dt' ({r.physics_dt}): "
            "need 0 < physics_dt <= control_dt, both finite"
        )
    ev = cfg.eval
    # in whole control steps, as services/eval/track.track_steps rounds them
    track_steps = round(ev.progress_track_s / r.control_dt) if math.isfinite(ev.progress_track_s) else 0
    if ev.progress_track_commands and not (
        ev.progress_track_envs >= 1 and track_steps > round(PROGRESS_TRACK_SETTLE_S / r.control_dt)
    ):
        raise ConfigError(
            f"config keys 'eval.progress_track_envs' ({ev.progress_track_envs}) and 'eval.progress_track_s' "
            f"({ev.progress_track_s}): with 'eval.progress_track_commands' set, at least 1 env and a control step "
            f"more than the {PROGRESS_TRACK_SETTLE_S} s left out at the start"
        )
    if substeps_of(r.control_dt, r.physics_dt) is None:
        raise ConfigError(
            f"config keys 'robot.control_dt' ({r.control_dt}) and 'robot.physics_dt' ({r.physics_dt}): "
            "the control period must be a whole multiple of the physics step"
        )
    if abs(d.dt - r.control_dt) > 1e-9:  # reference and rollout windows of the same K must span the same time
        raise ConfigError(
            f"config keys 'dataset.dt' ({d.dt}) and 'robot.control_dt' ({r.control_dt}) differ: the "
            "reference's knot spacing must be the actors' control step (set both)"
        )
    if disc.drop_groups and methods.prior_input(ppo.method, disc.input) == "kinematic":  # D sees AMP windows
        raise ConfigError(
            f"config keys 'discriminator.drop_groups' ({list(disc.drop_groups)}) and "
            f"'discriminator.input' / 'ppo.method' ('{disc.input}' / '{ppo.method}'): the feature "
            "ablations drop dynamics-window groups, D sees kinematic windows here"
        )
    if disc.reference_chunk > d.max_batch:
        raise ConfigError(
            f"config keys 'discriminator.reference_chunk' ({disc.reference_chunk}) and "
            f"'dataset.max_batch' ({d.max_batch}): the dataset service refuses queries of more "
            "windows than max_batch"
        )
    if disc.min_policy_windows > disc.replay_capacity:
        raise ConfigError(
            f"config keys 'discriminator.min_policy_windows' ({disc.min_policy_windows}) and "
            f"'discriminator.replay_capacity' ({disc.replay_capacity}): B_pi never holds enough "
            "windows for a first D update"
        )
    if e.command_curriculum == "tracking":
        modes = sorted(
            f.name.removesuffix("_commands")
            for f in dataclasses.fields(d)
            if f.name.endswith("_commands") and getattr(d, f.name)
        )
        missing = [m for m in modes if m not in e.command_mode_order]
        if missing or len(set(e.command_mode_order)) != len(e.command_mode_order):
            raise ConfigError(
                f"config keys 'env.command_mode_order' ({list(e.command_mode_order)}) and 'dataset.*_commands' "
                f"(modes {modes}): the order must name each command mode of the dataset once "
                f"(missing: {missing}; a mode the dataset lacks is skipped)"
            )
        if not modes:
            raise ConfigError(
                "config keys 'env.command_curriculum' ('tracking') and 'dataset.*_commands' (all empty): there are "
                "no command modes to add one at a time; set env.command_curriculum = 'off'"
            )
        if e.command_modes_start < 1:
            raise ConfigError(f"config key 'env.command_modes_start' ({e.command_modes_start}): start with 1 or more")
        if not 0.0 <= e.command_curriculum_smooth_s <= 60.0:
            raise ConfigError(
                f"config key 'env.command_curriculum_smooth_s' ({e.command_curriculum_smooth_s}): a time constant "
                "from 0 (no smoothing) to 60 s"
            )
        if not 0.0 <= e.tracking_smooth_s <= 5.0:
            raise ConfigError(
                f"config key 'env.tracking_smooth_s' ({e.tracking_smooth_s}): a time constant from 0 "
                "(the instantaneous velocity) to 5 s"
            )
        if not 0.0 <= e.command_curriculum_window_s <= 600.0:
            raise ConfigError(
                f"config key 'env.command_curriculum_window_s' ({e.command_curriculum_window_s}): a time constant "
                "needs 0 <= s <= 600 (0: a decay of 0.9 per chunk)"
            )
        if not 0.0 < e.command_curriculum_up <= 1.0 or e.command_curriculum_hold < 1:
            raise ConfigError(
                f"config keys 'env.command_curriculum_up' ({e.command_curriculum_up}) and "
                f"'env.command_curriculum_hold' ({e.command_curriculum_hold}): need 0 < up <= 1 (the quality is in "
                "[0, 1]) and hold >= 1 chunk"
            )
    if not 0.0 <= e.gait_contact_speed <= 10.0:  # also false for NaN
        raise ConfigError(f"config key 'env.gait_contact_speed' ({e.gait_contact_speed}): 0 (off) to 10 m/s")
    if not 1 <= e.obs_history <= 50:
        raise ConfigError(f"config key 'env.obs_history' ({e.obs_history}): stack 1 to 50 actor frames")
    obs_bytes = e.rollout_steps * e.num_envs * e.obs_history * MAX_ACTOR_FRAME * 4  # float32 [T, E, H Do]
    if obs_bytes > 0.75 * cfg.transport.max_message_bytes:
        raise ConfigError(
            f"config keys 'env.obs_history' ({e.obs_history}), 'env.num_envs' ({e.num_envs}) and "
            f"'env.rollout_steps' ({e.rollout_steps}): a chunk's observations alone would take up to "
            f"{obs_bytes / 2**20:.0f} MiB of the {cfg.transport.max_message_bytes / 2**20:.0f} MiB "
            "'transport.max_message_bytes'; stack fewer frames, use fewer envs or steps, or raise the limit"
        )
    if e.nthread < -1:
        raise ConfigError(f"config key 'env.nthread' ({e.nthread}): N >= 1 threads, 0 (calling thread) or -1 (auto)")
    if cfg.transport.max_queue_bytes < cfg.transport.max_message_bytes:
        raise ConfigError(
            f"config key 'transport.max_queue_bytes' ({cfg.transport.max_queue_bytes}): at least "
            f"'transport.max_message_bytes' ({cfg.transport.max_message_bytes}), so that a largest message fits"
        )
    if e.push_success_window_s < cfg.robot.control_dt or e.push_success_min_dv <= 0.0:
        raise ConfigError(
            f"config keys 'env.push_success_window_s' ({e.push_success_window_s}) and 'env.push_success_min_dv' "
            f"({e.push_success_min_dv}): a recovery trial needs a window of at least one control step "
            f"({cfg.robot.control_dt} s) and a push of more than 0 m/s"
        )
    if e.push_curriculum == "success":
        if not 0.0 <= e.push_success_down <= e.push_success_up <= 1.0 or e.push_curriculum_step <= 0.0:
            raise ConfigError(
                f"config keys 'env.push_success_down' ({e.push_success_down}), 'env.push_success_up' "
                f"({e.push_success_up}) and 'env.push_curriculum_step' ({e.push_curriculum_step}): need "
                "0 <= down <= up <= 1 (a fraction of pushes) and a step > 0"
            )
        idle = pushes_off(e)  # the default mode with no pushes: nothing to grow, nothing to check
        if not idle and e.push_dv_end <= e.push_dv_start:
            raise ConfigError(
                "config key 'env.push_curriculum' ('success'): the pushes cannot grow (needs env.push_dv_end "
                f"({e.push_dv_end}) > env.push_dv_start ({e.push_dv_start}); for no pushes set both to 0 or "
                "env.events_off = ['push'])"
            )
        if not idle and e.push_interval_s[0] < e.push_success_window_s:
            raise ConfigError(
                f"config keys 'env.push_interval_s' ({list(e.push_interval_s)}) and 'env.push_success_window_s' "
                f"({e.push_success_window_s}): a push could land inside the last one's window and hide its trial "
                "from the push curriculum"
            )
    if e.curriculum == "survival" and e.curriculum_up_s > e.episode_length_s:
        raise ConfigError(
            f"config keys 'env.curriculum_up_s' ({e.curriculum_up_s}) and 'env.episode_length_s' "
            f"({e.episode_length_s}): the survival time is capped at the episode length, so the "
            "curriculum level would never rise"
        )
    return cfg


def parse_override(text: str) -> tuple[list[str], Any]:
    """Parse ``section.key=value``; the value is read as a TOML value, or as a bare string if that fails."""
    if "=" not in text:
        raise ConfigError(f"override '{text}' is not of the form section.key=value")
    path, raw = text.split("=", 1)
    keys = [p.strip() for p in path.strip().split(".") if p.strip()]
    if not keys:
        raise ConfigError(f"override '{text}' has no key")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return keys, value


def _nest(keys: list[str], value: Any) -> dict[str, Any]:
    out: dict[str, Any] = {keys[-1]: value}
    for k in reversed(keys[:-1]):
        out = {k: out}
    return out


def _merge(a: dict[str, Any], b: dict[str, Any]) -> dict[str, Any]:
    out = dict(a)
    for k, v in b.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def load_config(
    path: str | Path | None = None, overrides: list[str] | tuple[str, ...] = (), *, stored: bool = False
) -> Config:
    """Defaults, then the TOML file at ``path`` (if any), then each ``section.key=value`` override.

    ``stored``: the file is a config a run wrote whole (a run directory's ``config.toml``, which ``adp up
    --resume`` reads), so a key it lacks takes the value it ran with (``fill_stored``), not today's default."""
    table: dict[str, Any] = {}
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"config file '{p}' does not exist")
        try:
            table = tomllib.loads(p.read_text(encoding="utf-8"))
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
            raise ConfigError(f"config file '{p}' is not valid TOML: {e}") from e
        except OSError as e:  # no permission, an I/O error
            raise ConfigError(f"config file '{p}' cannot be read: {e}") from e
        if stored:
            table = fill_stored(table)
    for text in overrides:
        keys, value = parse_override(text)
        table = _merge(table, _nest(keys, value))
    return check_config(_build(Config, table))


# Keys whose default changed after runs were stored, with the value those runs had before the key existed. A
# stored config (a checkpoint's, a dataset manifest's) is written whole, so a key it lacks predates the key, and
# the run behaved as this value says, not as today's default. Never applied to a user's partial file.
STORED_BEFORE_KEY: dict[str, Any] = {
    "env.action_scale_mode": "uniform",  # session 6: "effort" became the default
    # session 13: the recipe of results/adp-steps-seed0 became the default (docs/learner.md (q)); each of these
    # keys came in "off until measured", with the behaviour before it as its default
    "env.obs_history": 1,
    "env.push_curriculum": "level",
    "env.push_dv_start": 0.0,
    "env.push_success_up": 0.8,
    "env.push_success_down": 0.6,
    "dataset.stand_steps": False,
    "ppo.symmetry_augment": False,
    "discriminator.symmetry_augment": False,
    "ppo.num_threads": 1,
    "ppo.obs_norm_known": False,  # session 14, off by default: listed for the day it is switched on
    # session 15: the turn from step 0, as products of the command and the clock (docs/learner.md (s))
    "ppo.command_clock_inputs": False,
    "env.command_modes_start": 2,
    # session 20: the command curriculum's average spans two episodes (docs/learner.md (v))
    "env.command_curriculum_window_s": 0.0,
    "env.tracking_smooth_s": 0.0,  # session 20, off by default: listed for the day it is switched on
}


def fill_stored(table: Mapping[str, Any], section: str | None = None) -> dict[str, Any]:
    """A stored config table with every ``STORED_BEFORE_KEY`` key it lacks set to that value; ``section`` names
    the table when it is one section (a dataset manifest's ``dataset``). Sections it lacks stay absent."""
    out = {k: dict(v) if isinstance(v, Mapping) else v for k, v in table.items()}
    for dotted, value in STORED_BEFORE_KEY.items():
        sec, key = dotted.split(".", 1)
        if section is not None:
            if sec == section and key not in out:
                out[key] = value
        elif isinstance(out.get(sec), dict) and key not in out[sec]:
            out[sec][key] = value
    return out


def config_from_dict(table: dict[str, Any]) -> Config:
    """Rebuild a Config from ``config_to_dict`` output (e.g. a run directory's config file); checked like a load."""
    return check_config(_build(Config, table))


def section_from_dict(cls: type[SectionT], table: dict[str, Any], key: str) -> SectionT:
    """One section (e.g. ``DatasetConfig`` from a dataset manifest, ``key`` = 'dataset') over its defaults: types
    and options checked, not the cross-field checks (they need the whole config)."""
    out: SectionT = _build(cls, table, key)
    return out


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """A plain nested dict of the config (tuples as lists), suitable for TOML, JSON or msgpack."""

    def conv(v: Any) -> Any:
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            return {f.name: conv(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, tuple | list):
            return [conv(x) for x in v]
        return v

    return conv(cfg)


def config_docs(cfg: Any, prefix: str = "") -> list[tuple[str, Any, str]]:
    """(key, value, doc) rows for every leaf field, in declaration order."""
    rows: list[tuple[str, Any, str]] = []
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        key = f"{prefix}.{f.name}" if prefix else f.name
        if dataclasses.is_dataclass(v):
            rows.extend(config_docs(v, key))
        else:
            rows.append((key, v, f.metadata.get("doc", "")))
    return rows


def to_toml(cfg: Config) -> str:
    """The effective config as TOML text, each field preceded by its doc as a comment."""

    def fmt(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, tuple | list):
            return "[" + ", ".join(fmt(x) for x in v) + "]"
        if isinstance(v, float):
            return repr(v)
        return str(v)

    lines: list[str] = []
    for sec in dataclasses.fields(cfg):
        section = getattr(cfg, sec.name)
        lines.append(f"[{sec.name}]  # {sec.metadata.get('doc', '')}")
        for f in dataclasses.fields(section):
            lines.append(f"# {f.metadata.get('doc', '')}")
            lines.append(f"{f.name} = {fmt(getattr(section, f.name))}")
        lines.append("")
    return "\n".join(lines)
