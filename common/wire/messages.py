"""Every message type of the system: its schema (name, version, field specs, semantic check) and the by-kind
``encode`` / ``decode`` / ``validate`` over them (see docs/transport.md, whose schema tables ``adp docs`` generates
from this module).

Shape patterns use symbolic dims that must agree across the fields of one message: T (steps in a chunk), E (envs
of an actor), Do / Dc (actor / critic observation sizes), A (action size), W (flattened dynamics-feature window
K*F of the paper's D_dyn, Sec. Method), Wk (kinematic window), N (windows in a batch).

Design (issue 14): ``common.wire.codec`` is the format and takes a schema explicitly; the registry ``REGISTRY``
is a literal of the schema constants below, built when this module is imported, and the by-kind functions live
here beside it, so nothing can encode or decode before the registry is full and the codec imports nothing of
this module. To add or amend a message: edit its ``Schema(...)`` below and add it to ``REGISTRY``, bump
``version`` when its fields change, add a round-trip case to ``tests/test_wire.py`` (``EXAMPLES``), and run
``adp docs`` to regenerate docs/transport.md (``tests/test_docs.py`` fails while the page is stale).
"""

from __future__ import annotations

import math
import typing
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from common import methods
from common.config import DiscActivation
from common.env import curriculum
from common.rl.reward import REG_PREFIX, TASK_PREFIX
from common.wire import codec
from common.wire.codec import (
    Message,
    Schema,
    WireError,
    WireLimits,
    array,
    array_map,
    boolean,
    float_map,
    floating,
    integer,
    string,
    struct_,
    tree,
)

F32 = "float32"
ADMIN_COMMANDS = ("status", "pause", "resume", "checkpoint", "scale", "stop")
ERROR_KINDS = ("bad_request", "unavailable", "internal")


# ---------------------------------------------------------------------------------------------------------------
# Semantic validation: the ONE place per message (issues 12, 14). ``Schema.check`` functions run inside
# ``codec.validate`` (so on encode and decode); the ``check_*_for`` functions check a body against the consumer's
# local state (its network's parameter names, shapes and dtypes) and are called by the consumers, in the subscriber
# callback, before anything is adopted. All raise WireError naming the field.

ParamSpec = Mapping[str, tuple[tuple[int, ...], str]]  # parameter name -> (shape, dtype name)
MAX_ID_LEN = 256  # ids (incarnations, actor / replica / request ids) are short; a megabyte id is an attack


def _short(names: Any, n: int = 4) -> str:
    items = [str(x)[:40] for x in list(names)[:n]]
    return str(items) + (" ..." if len(list(names)) > n else "")


def _dims_at_least_one(a: np.ndarray, names: str, field: str) -> None:
    for name, size in zip(names.split(","), a.shape, strict=False):
        if size < 1:
            raise WireError(f"dim '{name}' is {size}: must be >= 1 (shape {a.shape})", field)


def _non_negative(body: Mapping[str, Any], *fields: str) -> None:
    for f in fields:
        v = body.get(f)
        if v is not None and v < 0:
            raise WireError(f"{v} is negative", f)


def _id(body: Mapping[str, Any], *fields: str) -> None:
    for f in fields:
        v = body.get(f)
        if v is not None and not 1 <= len(v) <= MAX_ID_LEN:
            raise WireError(f"an id of {len(v)} characters (expected 1..{MAX_ID_LEN})", f)


def check_params(params: Mapping[str, np.ndarray], spec: ParamSpec, field: str = "params") -> None:
    """``params`` has exactly the names of ``spec``, each with its shape and dtype."""
    missing, extra = sorted(set(spec) - set(params)), sorted(set(params) - set(spec))
    if missing or extra:
        raise WireError(
            f"parameter names differ from the local network: missing {_short(missing)}, unexpected {_short(extra)}",
            field,
        )
    for name, (shape, dtype) in spec.items():
        a = params[name]
        if a.dtype.name != dtype:
            raise WireError(f"dtype {a.dtype.name}, the local network has {dtype}", f"{field}.{name}")
        if tuple(a.shape) != tuple(shape):
            raise WireError(f"shape {tuple(a.shape)}, the local network has {tuple(shape)}", f"{field}.{name}")


# The prior terms a chunk may carry: one per method with a prior (common/methods.py), under its reward_term.
PRIOR_TERMS: tuple[str, ...] = tuple(m.reward_term for m in methods.TABLE if m.reward_term is not None)


def _check_reward_terms(terms: Mapping[str, np.ndarray]) -> None:
    """At least one term; every name ``task/<name>``, ``reg/<name>`` or one method's prior term; one prior at most."""
    if not terms:
        raise WireError("no reward term", "reward_terms")
    priors = [name for name in terms if name in PRIOR_TERMS]
    for name in terms:
        if name not in PRIOR_TERMS and not any(
            name.startswith(p) and len(name) > len(p) for p in (TASK_PREFIX, REG_PREFIX)
        ):
            raise WireError(
                f"not a reward-term name: expected '{TASK_PREFIX}<name>', '{REG_PREFIX}<name>' or one of "
                f"{list(PRIOR_TERMS)}",
                f"reward_terms.{name[:60]}",
            )
    if len(priors) > 1:
        raise WireError(f"prior terms {priors}: a chunk carries the prior of one method", "reward_terms")


def _check_rollout_chunk(b: Mapping[str, Any]) -> None:
    """T, E and every feature size >= 1 (the shapes already agree across fields), counters >= 0, the incarnation
    a real id, well-named reward terms, time-outs only where an episode ended."""
    _dims_at_least_one(b["obs"], "T,E,Do", "obs")
    for f, names in (("critic_obs", "T,E,Dc"), ("actions", "T,E,A"), ("windows", "T,E,W"), ("kin_windows", "T,E,Wk")):
        if f in b:
            _dims_at_least_one(b[f], names, f)
    _non_negative(b, "seq", "policy_version", "d_version")
    _id(b, "actor_id", "policy_incarnation")
    _check_reward_terms(b["reward_terms"])
    if np.any(b["timeouts"] & ~b["dones"]):
        raise WireError("set at a step where dones is not", "timeouts")
    _check_curriculum(b)


def _check_curriculum(b: Mapping[str, Any]) -> None:
    """A curriculum state (``rollout_chunk`` and ``policy_weights``): known keys, values in their bounds."""
    state = b.get("curriculum")
    if state and (why := curriculum.check_state(state)) is not None:
        raise WireError(why, "curriculum")


# v3 (issue 14): the prior reward travels in reward_terms for every method (ADP's own adp_reward field is gone),
# term names are checked here, and the never-sent `values` is removed.
# v4 (session 8): the optional curriculum state.
ROLLOUT_CHUNK = Schema(
    "rollout_chunk",
    4,
    {
        "actor_id": string(doc="sending actor"),
        "seq": integer(doc="per-actor chunk counter, increasing"),
        "policy_version": integer(doc="version of the policy that acted"),
        "policy_incarnation": string(
            doc="incarnation of the learner whose weights acted (policy_weights); required: a "
            "chunk whose weights cannot be told apart from another learner's is not trained on"
        ),
        "obs": array(
            F32, ("T", "E", "Do"), doc="raw actor observations o_t (normalised with obs_norm inside the policy)"
        ),
        "critic_obs": array(F32, ("T", "E", "Dc"), doc="privileged critic observations"),
        "actions": array(F32, ("T", "E", "A"), doc="sampled actions a_t"),
        "log_probs": array(F32, ("T", "E"), doc="log pi_old(a_t | o_t)"),
        "reward_terms": array_map(
            F32,
            ("T", "E"),
            doc=(
                "the terms of eq. 1 by name, before the top-level weights: task/NAME and reg/NAME each already "
                "multiplied by its env.NAME weight (their sums are r^G and r^R); the method's prior term "
                "(prior/METHOD, common/methods.py) is r^D itself, 0 where its window is padded. The learner multiplies "
                "the groups by w_G, w_D, w_R"
            ),
        ),
        "dones": array("bool", ("T", "E"), doc="episode ended after step t (termination or time-out)"),
        "timeouts": array("bool", ("T", "E"), doc="episode ended by time-out (bootstrap, do not treat as terminal)"),
        "windows": array(
            F32, ("T", "E", "W"), doc="dynamics-feature window ending at step t (what D_phi or eq. 11 scores)"
        ),
        "window_valid": array(
            "bool",
            ("T", "E"),
            optional=True,
            doc="the window lies inside one episode (the actor's; the learner does not read it)",
        ),
        "kin_windows": array(
            F32,
            ("T", "E", "Wk"),
            optional=True,
            doc="kinematic-feature windows (2 frames), sent when the prior scores kinematic windows "
            "(AMP, or discriminator.input = 'kinematic')",
        ),
        "d_version": integer(
            optional=True, doc="discriminator version that scored the prior term (adversarial priors)"
        ),
        "last_obs": array(
            F32, ("E", "Do"), optional=True, doc="o_{T}, after the last step (the learner does not read it)"
        ),
        "last_critic_obs": array(F32, ("E", "Dc"), doc="s_{T}, for bootstrapping V at the end of the chunk"),
        "timeout_critic_obs": array(
            F32,
            ("T", "E", "Dc"),
            optional=True,
            doc="s_final of episodes that timed out at step t (zeros elsewhere), for the bootstrap; "
            "without it the learner bootstraps with V(s_t)",
        ),
        "episode_stats": float_map(optional=True, doc="means over episodes finished in this chunk"),
        "curriculum": float_map(
            finite=True,
            optional=True,
            doc="the actor's curriculum state after this chunk (levels and running counts, keys of "
            "common/env/curriculum.py STATE_BOUNDS); the learner checkpoints the newest",
        ),
    },
    "A chunk of T steps of E environments, actor -> learner.",
    _check_rollout_chunk,
)


def check_rollout_chunk_for(
    b: Mapping[str, Any],
    *,
    obs_dim: int,
    critic_obs_dim: int,
    action_dim: int,
    max_abs_obs: float,
    max_abs_log_prob: float,
    max_abs_reward: float,
) -> None:
    """A (validated) ``rollout_chunk`` fits the learner: its network's observation / action sizes, and every value
    within the learner's bounds (finite is not enough: one reward of 1e38 overflows the returns)."""
    for f, want in (("obs", obs_dim), ("critic_obs", critic_obs_dim), ("actions", action_dim)):
        if b[f].shape[-1] != want:
            raise WireError(f"shape {b[f].shape} does not match the learner's size {want} on the last axis", f)
    bounds = [
        (f, max_abs_obs) for f in ("obs", "critic_obs", "actions", "last_critic_obs", "timeout_critic_obs", "last_obs")
    ]
    bounds += [("log_probs", max_abs_log_prob)]
    arrays = [(f, b[f], bound) for f, bound in bounds if f in b]
    arrays += [(f"reward_terms.{k}", v, max_abs_reward) for k, v in b["reward_terms"].items()]
    for f, a, bound in arrays:
        if a.size and (peak := float(np.max(np.abs(a)))) > bound:
            raise WireError(f"|value| up to {peak:.3g} exceeds the bound {bound:.3g}", f)


def _check_feature_windows(b: Mapping[str, Any]) -> None:
    _dims_at_least_one(b["windows"], "N,W", "windows")
    _non_negative(b, "seq", "policy_version")
    _id(b, "actor_id")


FEATURE_WINDOWS = Schema(
    "feature_windows",
    1,
    {
        "actor_id": string(),
        "seq": integer(),
        "policy_version": integer(optional=True),
        "windows": array(F32, ("N", "W"), doc="policy dynamics-feature windows for D_phi's fake batch"),
    },
    "Policy windows, actor -> discriminator trainer.",
    _check_feature_windows,
)

OBS_NORM = struct_(
    {
        "mean": array("float64", ("Do",)),
        "var": array("float64", ("Do",)),
        "count": floating(),
    },
    doc="running observation normaliser of the actor observations",
)


def _check_policy_weights(b: Mapping[str, Any]) -> None:
    _non_negative(b, "version")
    _id(b, "incarnation")
    if not b["params"]:
        raise WireError("no parameters", "params")
    norm = b["obs_norm"]
    _dims_at_least_one(norm["mean"], "Do", "obs_norm.mean")
    if np.any(norm["var"] < 0):
        raise WireError("negative variances", "obs_norm.var")
    if norm["count"] < 0:
        raise WireError(f"{norm['count']} is negative", "obs_norm.count")
    std = b.get("action_std")
    if std is not None and (std.size < 1 or np.any(std <= 0)):
        raise WireError("must hold one std > 0 per action", "action_std")
    for actor, seq in (b.get("done_seq") or {}).items():
        if seq < 0 or seq != int(seq):
            raise WireError(f"{seq} for '{actor}' is not a chunk seq (an integer >= 0)", "done_seq")
    _check_curriculum(b)


def check_policy_weights_for(
    body: Mapping[str, Any], spec: ParamSpec, obs_dim: int, fixed: Mapping[str, np.ndarray] | None = None
) -> None:
    """A ``policy_weights`` body fits the local actor: parameter names, shapes and dtypes of ``spec``
    (``networks.param_spec`` of a GaussianActor of this env's sizes), normaliser of ``obs_dim``, and the entries
    of ``fixed`` equal to its values (``input_products``: which inputs the net multiplies is not learned)."""
    check_params(body["params"], spec)
    for name, want in (fixed or {}).items():
        if not np.array_equal(np.asarray(body["params"][name]), want):
            raise WireError(
                f"values {np.asarray(body['params'][name]).tolist()}, this actor has {want.tolist()}", f"params.{name}"
            )
    if body["obs_norm"]["mean"].shape != (obs_dim,):
        raise WireError(
            f"shape {body['obs_norm']['mean'].shape}, this env's observation is ({obs_dim},)", "obs_norm.mean"
        )
    std, log_std = body.get("action_std"), spec.get("log_std")
    if std is not None and log_std is not None and tuple(std.shape) != tuple(log_std[0]):
        raise WireError(f"shape {std.shape}, the local network has {tuple(log_std[0])}", "action_std")


# v2 (sessions 7-8): the optional done_seq and curriculum; a v1 actor would reject them as unknown fields, so the
# version says why.
POLICY_WEIGHTS = Schema(
    "policy_weights",
    2,
    {
        "version": integer(doc="policy version, +1 per PPO update"),
        "method": string(choices=methods.NAMES, doc="the learner's ppo.method (recorded; actors do not read it)"),
        "params": array_map(F32, None, doc="actor network state_dict (name -> tensor as float32)"),
        "obs_norm": OBS_NORM,
        "action_std": array(
            F32, ("A",), optional=True, doc="exploration std exp(log_std) (also in params; for tools, actors ignore it)"
        ),
        "incarnation": string(
            optional=True, doc="id of the learner process (uuid4 hex; every learner sends it): versions restart with it"
        ),
        "done_seq": float_map(
            finite=True,
            optional=True,
            doc="actor id -> the highest seq of its chunks that no longer wait at the learner (used or dropped); "
            "an actor keeps at most env.chunks_per_version of its chunks past it in flight (services/actor/flow.py)",
        ),
        "curriculum": float_map(
            finite=True,
            optional=True,
            doc="the newest curriculum state the learner has (from a chunk, or its checkpoint): an actor starts from "
            "it before its first chunk, so a resumed run goes on at the difficulty it reached",
        ),
    },
    "The actor's policy, learner -> actors (no critic).",
    _check_policy_weights,
)

DISC_META_KEYS = ("activation", "input_clip", "reward_scale")
DISC_ACTIVATIONS: tuple[str, ...] = typing.get_args(DiscActivation)  # what D_phi builds (common/prior/discriminator)
DISC_BUFFERS = ("mean", "std", "keep_mask")
# Finite is not enough: an input_clip of 1e308 overflows the float32 clamp in D, a c_D of 1e308 makes r^D inf.
MAX_INPUT_CLIP = 1e6
MAX_REWARD_SCALE = 1e4  # = ppo.max_abs_reward's default: a larger c_D would only make the learner reject chunks


def _finite_number(v: Any, field: str, *, lo: float, hi: float) -> None:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise WireError(f"expected a number, got {type(v).__name__}", field)
    if not math.isfinite(v) or not lo <= v <= hi:
        raise WireError(f"{v} must be finite and in [{lo:g}, {hi:g}]", field)


def _check_disc_weights(b: Mapping[str, Any]) -> None:
    """Version >= 0, ids real, parameters present, ``meta`` a map of known, typed, finite settings."""
    _non_negative(b, "version")
    _id(b, "dataset_id", "incarnation")
    if not b["params"]:
        raise WireError("no parameters", "params")
    meta = b.get("meta")
    if meta is None:
        return
    if not isinstance(meta, Mapping):
        raise WireError(f"expected a map, got {type(meta).__name__}", "meta")
    unknown = sorted(set(meta) - set(DISC_META_KEYS))
    if unknown:
        raise WireError(f"unknown keys {_short(unknown)} (known: {list(DISC_META_KEYS)})", "meta")
    act = meta.get("activation")
    if act is not None and (not isinstance(act, str) or act not in DISC_ACTIVATIONS):
        raise WireError(f"{str(act)[:40]!r} is not one of {list(DISC_ACTIVATIONS)}", "meta.activation")
    if meta.get("input_clip") is not None:
        _finite_number(meta["input_clip"], "meta.input_clip", lo=0.0, hi=MAX_INPUT_CLIP)  # 0: no clipping
    if meta.get("reward_scale") is not None:
        _finite_number(meta["reward_scale"], "meta.reward_scale", lo=0.0, hi=MAX_REWARD_SCALE)


def check_disc_weights_for(body: Mapping[str, Any], net_spec: Callable[[int], ParamSpec]) -> None:
    """A ``disc_weights`` body fits the local D: normaliser buffers mean / std / keep_mask of one size W >= 1
    (std > 0, keep_mask 0/1 keeping n >= 1 inputs), and ``params`` with the names, shapes and dtypes of
    ``net_spec(n)`` (the replica's MLP for n inputs: ``networks.param_spec`` with a 'net.' prefix)."""
    buffers = body.get("buffers") or {}
    extra = sorted(set(buffers) - set(DISC_BUFFERS))
    if extra:
        raise WireError(f"unexpected buffers {_short(extra)}", "buffers")
    for name in DISC_BUFFERS:
        if name not in buffers:
            raise WireError("required buffer is missing", f"buffers.{name}")
        a = buffers[name]
        if a.ndim != 1 or a.shape[0] < 1 or a.shape != buffers["mean"].shape:
            raise WireError(
                f"shape {a.shape}: expected [W] like buffers.mean {buffers['mean'].shape}, W >= 1", f"buffers.{name}"
            )
    if np.any(buffers["std"] <= 0):
        raise WireError("must be > 0", "buffers.std")
    keep = buffers["keep_mask"]
    if np.any((keep != 0) & (keep != 1)) or not np.any(keep == 1):
        raise WireError("must be 0/1 and keep at least one input", "buffers.keep_mask")
    check_params(body["params"], net_spec(int(np.count_nonzero(keep == 1))))


DISC_WEIGHTS = Schema(
    "disc_weights",
    1,
    {
        "version": integer(doc="discriminator version, +1 per D update"),
        "params": array_map(F32, None, doc="D_phi state_dict"),
        "buffers": array_map(("float32", "float64"), None, optional=True, doc="feature normaliser etc."),
        "dataset_id": string(doc="id of the reference dataset D_dyn it was trained against"),
        "meta": tree(optional=True, doc="architecture and reward settings: activation, input_clip, reward_scale"),
        "incarnation": string(optional=True, doc="id of the trainer process (uuid4 hex): versions restart with it"),
    },
    "Discriminator D_phi, trainer -> reward replicas.",
    _check_disc_weights,
)

# v2 (issue 14): the never-sent (and never read) min_version is removed.
DISC_WEIGHTS_QUERY = Schema(
    "disc_weights_query",
    2,
    {
        "replica_id": string(optional=True, doc="who asks (for logs)"),
    },
    "A joining reward replica asks the trainer for the latest disc_weights (query on the weights key).",
    lambda b: _id(b, "replica_id"),
)


def _check_reward_request(b: Mapping[str, Any]) -> None:
    _dims_at_least_one(b["windows"], "N,W", "windows")
    _id(b, "request_id", "actor_id")


REWARD_REQUEST = Schema(
    "reward_request",
    1,
    {
        "request_id": string(),
        "windows": array(F32, ("N", "W")),
        "actor_id": string(optional=True),
    },
    "Windows to score, actor -> reward replica (query).",
    _check_reward_request,
)

REWARD_REPLY = Schema(
    "reward_reply",
    1,
    {
        "request_id": string(),
        "rewards": array(
            F32,
            ("N",),
            doc="r^D per window: the least-squares reward of D's output (eq. 10; the same "
            "formula under AMP), scaled by the trainer's reward_scale",
        ),
        "d": array(F32, ("N",), doc="raw discriminator output D_phi(window)"),
        "d_version": integer(),
        "replica_id": string(),
    },
    "Rewards for a reward_request.",
    lambda b: _non_negative(b, "d_version"),
)


def check_reward_reply_for(body: Mapping[str, Any], n: int) -> None:
    """A ``reward_reply`` answers a request of ``n`` windows: one reward and one D value per window."""
    if body["rewards"].shape != (n,):
        raise WireError(f"{body['rewards'].shape[0]} rewards for a request of {n} windows", "rewards")


ERROR = Schema(
    "error",
    1,
    {
        "error": string(choices=ERROR_KINDS, doc="bad_request: the request was invalid; unavailable: not ready"),
        "field": string(optional=True, doc="offending field of the request, if any"),
        "message": string(),
        "request_kind": string(optional=True),
    },
    "Error reply of any queryable.",
)

DATASET_WHAT = ("windows", "stats", "manifest", "clusters")
DATASET_FEATURES = ("dynamics", "kinematic")


def _check_dataset_query(b: Mapping[str, Any]) -> None:
    """n >= 1 and present for what='windows'; clusters only of the dynamics windows; seed >= 0; lo <= hi."""
    n = b.get("n")
    if n is not None and n < 1:
        raise WireError(f"{n} must be >= 1", "n")
    if b["what"] == "windows" and n is None:
        raise WireError("required when what='windows'", "n")
    if b["what"] == "clusters" and b.get("features", "dynamics") != "dynamics":
        raise WireError("clusters are served for the dynamics windows only (the Dynamics Reward baseline)", "features")
    _non_negative(b, "seed")
    r = b.get("command_range")
    if r is not None and np.any(r[:, 0] > r[:, 1]):
        raise WireError(f"lo > hi in {r.tolist()} (rows vx, vy, wz; columns lo, hi)", "command_range")


# v2 (issue 14): the never-sent request_id is removed; n for what='windows' and clusters of the dynamics windows
# only are checked here (they were the dataset service's own checks).
DATASET_QUERY = Schema(
    "dataset_query",
    2,
    {
        "what": string(choices=DATASET_WHAT, doc="clusters: per-trajectory window mean/std (Dynamics Reward, eq. 11)"),
        "features": string(
            choices=DATASET_FEATURES,
            optional=True,
            doc="reference windows: dynamics (D_dyn, default) or kinematic (AMP baseline, IK of D_dyn)",
        ),
        "n": integer(optional=True, doc="number of windows (what='windows')"),
        "command_range": array(
            ("float32", "float64"),
            (3, 2),
            optional=True,
            doc="[vx, vy, yaw] x [lo, hi]: windows of trajectories with commands in range (tools and "
            "tests; the training services sample the whole reference)",
        ),
        "seed": integer(optional=True, doc="sampling seed (the trainer's reference cache sends one per chunk)"),
    },
    "Query to the dataset service.",
    _check_dataset_query,
)

DATASET_REPLY = Schema(
    "dataset_reply",
    1,
    {
        "what": string(choices=DATASET_WHAT),
        "dataset_id": string(),
        "features": string(
            choices=DATASET_FEATURES, optional=True, doc="which reference the reply holds (absent: dynamics)"
        ),
        "windows": array(F32, ("N", "W"), optional=True, doc="reference windows from D_dyn (or its kinematic windows)"),
        "commands": array(F32, ("N", 3), optional=True, doc="command of the trajectory each window came from"),
        "stats": array_map(("float32", "float64"), None, optional=True, doc="feature normaliser (mean, std)"),
        "manifest": tree(optional=True, doc="dataset description (trajectories, config, hashes)"),
        "clusters": array_map(
            ("float32", "float64"),
            None,
            optional=True,
            doc="what='clusters': centres [C, 3], mean [C, W], std [C, W] per reference trajectory",
        ),
    },
    "Reply of the dataset service.",
)

STATUS = Schema(
    "status",
    1,
    {
        "role": string(),
        "id": string(),
        "version": integer(doc="the version the service is at (policy, D or dataset)"),
        "metrics": float_map(doc="core metrics dict[str, float]"),
        "time": floating(optional=True, doc="sender's unix time in seconds"),
    },
    "A service's status: the reply to an admin {command: status} query.",
)


def _check_admin(b: Mapping[str, Any]) -> None:
    args = b.get("args")
    if args is not None and not isinstance(args, Mapping):  # the tree allows a list; every handler reads args.get
        raise WireError(f"expected a map of arguments, got {type(args).__name__}", "args")


# v2 (issue 14): the never-sent target (the key expression picks the target) and request_id are removed.
ADMIN = Schema(
    "admin",
    2,
    {
        "command": string(
            choices=ADMIN_COMMANDS, doc="to adp/admin/all, adp/admin/ROLE or adp/admin/ROLE/ID: the key picks who"
        ),
        "args": tree(
            optional=True,
            doc="e.g. {'role': 'actor', 'replicas': 2} for scale; {'action': 'save' | 'list'} "
            "to the learner, {'dir': ...} to the D trainer for checkpoint",
        ),
    },
    "An operator command (put, or query for an ack).",
    _check_admin,
)

# v2 (issue 14): the never-sent blob is removed.
ACK = Schema(
    "ack",
    2,
    {
        "ok": boolean(),
        "message": string(optional=True, doc="one line for the operator"),
        "result": tree(optional=True, doc="the handler's result, e.g. {'path': ...} of a checkpoint"),
    },
    "Generic success reply (admin commands).",
)

# ---------------------------------------------------------------------------------------------------------------
# The registry and the by-kind functions (the codec takes the schema explicitly; these look it up by kind)

REGISTRY: Mapping[str, Schema] = {
    s.name: s
    for s in (
        ROLLOUT_CHUNK,
        FEATURE_WINDOWS,
        POLICY_WEIGHTS,
        DISC_WEIGHTS,
        DISC_WEIGHTS_QUERY,
        REWARD_REQUEST,
        REWARD_REPLY,
        ERROR,
        DATASET_QUERY,
        DATASET_REPLY,
        STATUS,
        ADMIN,
        ACK,
    )
}
ALL_KINDS: tuple[str, ...] = tuple(REGISTRY)


def schema(kind: str) -> Schema:
    """The schema of message ``kind``; WireError naming 'kind' for an unknown one."""
    sch = REGISTRY.get(kind)
    if sch is None:
        raise WireError(f"unknown message kind {kind!r} (known: {sorted(REGISTRY)})", "kind")
    return sch


def validate(kind: str, body: Mapping[str, Any]) -> dict[str, Any]:
    """Check ``body`` against the schema of ``kind`` (fields and semantic check); returns it normalised."""
    return codec.validate(schema(kind), body)


def encode(
    kind: str, body: Mapping[str, Any], *, limits: WireLimits | None = None, validate_body: bool = True
) -> bytes:
    """Validate ``body`` against schema ``kind`` and pack it; raises WireError naming the field.
    ``validate_body=False`` is for tests that forge invalid messages (the receiver validates anyway)."""
    return codec.pack(schema(kind), body, limits=limits, validate_body=validate_body)


def decode(
    data: bytes | bytearray | memoryview,
    *,
    expect: str | tuple[str, ...] | None = None,
    limits: WireLimits | None = None,
) -> Message:
    """Unpack and validate a message of any kind of ``REGISTRY``; any failure raises WireError."""
    return codec.unpack(data, REGISTRY, expect=expect, limits=limits)
