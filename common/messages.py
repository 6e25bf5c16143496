"""The registry of every message type of the system: name, version and field specs (see docs/transport.md).

Shape patterns use symbolic dims that must agree across the fields of one message: T (steps in a chunk), E (envs
of an actor), Do / Dc (actor / critic observation sizes), A (action size), W (flattened dynamics-feature window
K*F of the paper's D_dyn, Sec. Method), Wk (kinematic window), N (windows in a batch).

To add or amend a message: edit its ``register(Schema(...))`` below, bump ``version`` on an incompatible change,
add a round-trip case to ``tests/test_wire.py`` (``EXAMPLES``), and update the table in docs/transport.md.
"""

from __future__ import annotations

from common.reward import METHODS as METHODS  # re-exported; the one definition of the learner methods
from common.wire import (
    Schema,
    array,
    array_map,
    binary,
    boolean,
    float_map,
    floating,
    integer,
    register,
    string,
    struct_,
    tree,
)

F32 = "float32"
ADMIN_COMMANDS = ("status", "pause", "resume", "checkpoint", "scale", "stop")
ERROR_KINDS = ("bad_request", "unavailable", "internal")

ROLLOUT_CHUNK = register(Schema("rollout_chunk", 1, {
    "actor_id": string(doc="sending actor"),
    "seq": integer(doc="per-actor chunk counter, increasing"),
    "policy_version": integer(doc="version of the policy that acted"),
    "policy_incarnation": string(optional=True, doc="incarnation of the learner whose weights acted (policy_weights)"),
    "obs": array(F32, ("T", "E", "Do"), doc="raw actor observations o_t (normalised with obs_norm inside the policy)"),
    "critic_obs": array(F32, ("T", "E", "Dc"), doc="privileged critic observations"),
    "actions": array(F32, ("T", "E", "A"), doc="sampled actions a_t"),
    "log_probs": array(F32, ("T", "E"), doc="log pi_old(a_t | o_t)"),
    "values": array(F32, ("T", "E"), optional=True, doc="V_old(s_t) if the actor evaluated the critic"),
    "reward_terms": array_map(F32, ("T", "E"), doc="unscaled task reward terms by name (reward/<name>)"),
    "dones": array("bool", ("T", "E"), doc="episode ended after step t (termination or time-out)"),
    "timeouts": array("bool", ("T", "E"), doc="episode ended by time-out (bootstrap, do not treat as terminal)"),
    "windows": array(F32, ("T", "E", "W"), doc="dynamics-feature window ending at step t (input of D_phi)"),
    "window_valid": array("bool", ("T", "E"), optional=True, doc="window lies inside one episode"),
    "kin_windows": array(F32, ("T", "E", "Wk"), optional=True, doc="kinematic-feature windows (ablations)"),
    "adp_reward": array(F32, ("T", "E"), optional=True, doc="ADP reward r_D computed by the actor (Eq. reward)"),
    "d_version": integer(optional=True, doc="discriminator version that produced adp_reward"),
    "last_obs": array(F32, ("E", "Do"), optional=True, doc="o_{T}, after the last step"),
    "last_critic_obs": array(F32, ("E", "Dc"), doc="s_{T}, for bootstrapping V at the end of the chunk"),
    "timeout_critic_obs": array(F32, ("T", "E", "Dc"), optional=True,
                                doc="s_final of episodes that timed out at step t (zeros elsewhere), for the bootstrap"),
    "episode_stats": float_map(optional=True, doc="means over episodes finished in this chunk"),
}, "A chunk of T steps of E environments, actor -> learner."))  # fmt: skip

FEATURE_WINDOWS = register(Schema("feature_windows", 1, {
    "actor_id": string(),
    "seq": integer(),
    "policy_version": integer(optional=True),
    "windows": array(F32, ("N", "W"), doc="policy dynamics-feature windows for D_phi's fake batch"),
}, "Policy windows, actor -> discriminator trainer."))  # fmt: skip

OBS_NORM = struct_({
    "mean": array("float64", ("Do",)),
    "var": array("float64", ("Do",)),
    "count": floating(),
}, doc="running observation normaliser of the actor observations")  # fmt: skip

POLICY_WEIGHTS = register(Schema("policy_weights", 1, {
    "version": integer(doc="policy version, +1 per PPO update"),
    "method": string(choices=METHODS),
    "params": array_map(F32, None, doc="actor network state_dict (name -> tensor as float32)"),
    "obs_norm": OBS_NORM,
    "action_std": array(F32, ("A",), optional=True, doc="exploration std, if not in params"),
    "incarnation": string(optional=True, doc="id of the learner process (uuid4 hex): versions restart with it"),
}, "The actor's policy, learner -> actors (no critic)."))  # fmt: skip

DISC_WEIGHTS = register(Schema("disc_weights", 1, {
    "version": integer(doc="discriminator version, +1 per D update"),
    "params": array_map(F32, None, doc="D_phi state_dict"),
    "buffers": array_map(("float32", "float64"), None, optional=True, doc="feature normaliser etc."),
    "dataset_id": string(doc="id of the reference dataset D_dyn it was trained against"),
    "meta": tree(optional=True, doc="architecture and reward settings: activation, input_clip, reward_scale"),
    "incarnation": string(optional=True, doc="id of the trainer process (uuid4 hex): versions restart with it"),
}, "Discriminator D_phi, trainer -> reward replicas."))  # fmt: skip

DISC_WEIGHTS_QUERY = register(Schema("disc_weights_query", 1, {
    "min_version": integer(optional=True, doc="answer only with weights at least this new"),
    "replica_id": string(optional=True, doc="who asks (for logs)"),
}, "A joining reward replica asks the trainer for the latest disc_weights (query on the weights key)."))  # fmt: skip

REWARD_REQUEST = register(Schema("reward_request", 1, {
    "request_id": string(),
    "windows": array(F32, ("N", "W")),
    "actor_id": string(optional=True),
}, "Windows to score, actor -> reward replica (query)."))  # fmt: skip

REWARD_REPLY = register(Schema("reward_reply", 1, {
    "request_id": string(),
    "rewards": array(F32, ("N",), doc="ADP reward r_D per window (paper's least-squares reward)"),
    "d": array(F32, ("N",), doc="raw discriminator output D_phi(window)"),
    "d_version": integer(),
    "replica_id": string(),
}, "Rewards for a reward_request."))  # fmt: skip

ERROR = register(Schema("error", 1, {
    "error": string(choices=ERROR_KINDS, doc="bad_request: the request was invalid; unavailable: not ready"),
    "field": string(optional=True, doc="offending field of the request, if any"),
    "message": string(),
    "request_kind": string(optional=True),
}, "Error reply of any queryable."))  # fmt: skip

DATASET_WHAT = ("windows", "stats", "manifest", "clusters")
DATASET_FEATURES = ("dynamics", "kinematic")

DATASET_QUERY = register(Schema("dataset_query", 1, {
    "what": string(choices=DATASET_WHAT, doc="clusters: per-trajectory window mean/std (Dynamics Reward, eq. 9)"),
    "features": string(choices=DATASET_FEATURES, optional=True,
                       doc="reference windows: dynamics (D_dyn, default) or kinematic (AMP baseline, IK of D_dyn)"),
    "n": integer(optional=True, doc="number of windows (what='windows')"),
    "command_range": array(("float32", "float64"), (3, 2), optional=True, doc="[vx, vy, yaw] x [lo, hi]"),
    "seed": integer(optional=True),
    "request_id": string(optional=True),
}, "Query to the dataset service."))  # fmt: skip

DATASET_REPLY = register(Schema("dataset_reply", 1, {
    "what": string(choices=DATASET_WHAT),
    "dataset_id": string(),
    "features": string(choices=DATASET_FEATURES, optional=True, doc="which reference the reply holds (absent: dynamics)"),
    "windows": array(F32, ("N", "W"), optional=True, doc="reference windows from D_dyn (or its kinematic windows)"),
    "commands": array(F32, ("N", 3), optional=True, doc="command of the trajectory each window came from"),
    "stats": array_map(("float32", "float64"), None, optional=True, doc="feature normaliser (mean, std)"),
    "manifest": tree(optional=True, doc="dataset description (trajectories, config, hashes)"),
    "clusters": array_map(("float32", "float64"), None, optional=True,
                          doc="what='clusters': centres [C, 3], mean [C, W], std [C, W] per reference trajectory"),
}, "Reply of the dataset service."))  # fmt: skip

STATUS = register(Schema("status", 1, {
    "role": string(),
    "id": string(),
    "version": integer(doc="the version the service is at (policy, D or dataset)"),
    "metrics": float_map(doc="core metrics dict[str, float]"),
    "time": floating(optional=True, doc="sender's unix time in seconds"),
}, "A service's status: the reply to an admin {command: status} query."))  # fmt: skip

ADMIN = register(Schema("admin", 1, {
    "command": string(choices=ADMIN_COMMANDS),
    "target": string(optional=True, doc="role or id; absent = all"),
    "args": tree(optional=True, doc="e.g. {'replicas': 2} for scale, {'path': ...} for checkpoint"),
    "request_id": string(optional=True),
}, "An operator command (put, or query for an ack)."))  # fmt: skip

ACK = register(Schema("ack", 1, {
    "ok": boolean(),
    "message": string(optional=True),
    "result": tree(optional=True),
    "blob": binary(optional=True),
}, "Generic success reply (admin commands)."))  # fmt: skip

ALL_KINDS: tuple[str, ...] = (
    "rollout_chunk", "feature_windows", "policy_weights", "disc_weights", "disc_weights_query", "reward_request",
    "reward_reply",
    "error", "dataset_query", "dataset_reply", "status", "admin", "ack",
)  # fmt: skip

if __name__ == "__main__":  # python -m common.messages > the schema section of docs/transport.md
    from common.wire import schema_table

    print(schema_table())
