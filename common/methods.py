"""The training methods (``ppo.method``) and everything that differs between them: one table (issue 14).

Every service, the CLI and the benches ask this table what a method needs; none compares method names itself.
Adding a method is adding a row here (and the code of its prior); ``tests/test_methods.py`` checks each property
against what the services actually do, and ``adp docs`` writes the table into docs/architecture.md.

Properties of a method:

- ``prior``: the kind of its prior reward r^D (eq. 1): ``none`` (trained on task + regularisation only, w_D = 0),
  ``adversarial`` (a learned discriminator D: a trainer process and reward replicas score windows, eq. 10 / the
  AMP style reward) or ``cluster`` (eq. 11, computed in the actor from the reference's per-trajectory clusters).
- ``prior_input``: the windows its prior scores: ``dynamics`` (D_dyn feature windows, K frames) or ``kinematic``
  (the AMP baseline's 2-frame kinematic windows); None without a prior. ``discriminator.input = 'kinematic'``
  switches an adversarial method to kinematic windows (``prior_input_for(cfg)``).
- ``processes``: the roles ``adp up`` (services/stack/supervisor.py) starts for it.
- ``dataset_parts``: what it needs from the dataset service, which prepares those parts at start.
- ``reward_term``: the name under which the actor puts r^D into the chunk's ``reward_terms`` (every method the
  same way; the learner weights it with w_D, eq. 1).
- ``ablations``: its runs are the rows of the paper's feature ablation (Table III) and window study (Fig. 6).
"""

from __future__ import annotations

import typing
from dataclasses import dataclass
from typing import Any, Literal, Protocol

# The method names: the type of ``ppo.method`` (common/config.py checks it at load); the table below has a row
# for each, and nothing else (checked at import). This module imports nothing of the project, so the config can
# ask it (e.g. its cross-field checks) without a cycle.
MethodName = Literal["vanilla", "adp", "amp", "dynamics_reward"]


class Configured(Protocol):
    """The part of a ``common.config.Config`` the table's helpers read."""

    @property
    def ppo(self) -> Any: ...

    @property
    def discriminator(self) -> Any: ...


PRIOR_KINDS = ("none", "adversarial", "cluster")
PRIOR_INPUTS = ("dynamics", "kinematic")
ROLES = ("dataset", "disc_trainer", "reward", "learner", "actor")  # in the order `adp up` starts them
DATASET_PARTS = ("dynamics_windows", "kinematic_windows", "clusters")
_ADVERSARIAL_ROLES = ("disc_trainer", "reward")


@dataclass(frozen=True)
class Method:
    """One row of the table; ``__post_init__`` refuses a row whose properties contradict each other."""

    name: str
    label: str  # the paper's row name (Table I)
    prior: str  # PRIOR_KINDS
    prior_input: str | None  # PRIOR_INPUTS, None without a prior
    processes: tuple[str, ...]  # ROLES `adp up` starts
    dataset_parts: tuple[str, ...]  # DATASET_PARTS the dataset service prepares
    reward_term: str | None  # 'prior/<name>', None without a prior
    ablations: bool = False
    doc: str = ""

    def __post_init__(self) -> None:
        where = f"method {self.name!r}"
        if self.prior not in PRIOR_KINDS:
            raise ValueError(f"{where}: prior {self.prior!r} is not one of {list(PRIOR_KINDS)}")
        if (self.prior == "none") != (self.prior_input is None) or (self.prior_input not in (None, *PRIOR_INPUTS)):
            raise ValueError(f"{where}: prior_input {self.prior_input!r} does not fit prior {self.prior!r}")
        if (self.prior == "none") != (self.reward_term is None) or (
            self.reward_term is not None and self.reward_term != f"prior/{self.name}"
        ):
            raise ValueError(f"{where}: reward_term {self.reward_term!r} (expected 'prior/{self.name}' or None)")
        if unknown := set(self.processes) - set(ROLES):
            raise ValueError(f"{where}: unknown processes {sorted(unknown)}")
        if not {"learner", "actor"} <= set(self.processes):
            raise ValueError(f"{where}: every method needs a learner and actors")
        if (self.prior == "adversarial") != (set(_ADVERSARIAL_ROLES) <= set(self.processes)):
            raise ValueError(f"{where}: a discriminator trainer and reward replicas exactly for an adversarial prior")
        if unknown := set(self.dataset_parts) - set(DATASET_PARTS):
            raise ValueError(f"{where}: unknown dataset parts {sorted(unknown)}")
        if bool(self.dataset_parts) != ("dataset" in self.processes):
            raise ValueError(f"{where}: a dataset process exactly when dataset parts are needed")

    @property
    def has_discriminator(self) -> bool:
        """A discriminator trainer and reward replicas run (the actors send them windows and ask them for r^D)."""
        return self.prior == "adversarial"


TABLE: tuple[Method, ...] = (
    Method(
        "vanilla",
        "Vanilla RL",
        prior="none",
        prior_input=None,
        processes=("learner", "actor"),
        dataset_parts=(),
        reward_term=None,
        doc="PPO on task + regularisation (w_D = 0); no reference data",
    ),
    Method(
        "adp",
        "ADP",
        prior="adversarial",
        prior_input="dynamics",
        processes=ROLES,
        dataset_parts=("dynamics_windows",),
        reward_term="prior/adp",
        ablations=True,
        doc="the paper: a least-squares D on dynamics-feature windows from SRBD trajectory optimisation (eq. 10)",
    ),
    Method(
        "amp",
        "AMP",
        prior="adversarial",
        prior_input="kinematic",
        processes=ROLES,
        dataset_parts=("kinematic_windows",),
        reward_term="prior/amp",
        doc="baseline: the same D machinery on kinematic windows (IK of the reference), docs/amp.md",
    ),
    Method(
        "dynamics_reward",
        "Dynamics Reward",
        prior="cluster",
        prior_input="dynamics",
        processes=("dataset", "learner", "actor"),
        dataset_parts=("clusters",),
        reward_term="prior/dynamics_reward",
        doc="baseline: eq. 11 against per-trajectory window clusters, computed in the actor; no D",
    ),
)
METHODS: dict[str, Method] = {m.name: m for m in TABLE}
NAMES: tuple[str, ...] = tuple(METHODS)
if NAMES != typing.get_args(MethodName):
    raise RuntimeError(f"common/methods.py: the table lists {NAMES}, MethodName {typing.get_args(MethodName)}")


def spec(name: str) -> Method:
    """The row of ``ppo.method`` = ``name``; ValueError naming the key for an unknown one."""
    try:
        return METHODS[name]
    except KeyError:
        raise ValueError(f"ppo.method: '{name}' is not one of {list(NAMES)}") from None


def prior_input(method: str, discriminator_input: str) -> str | None:
    """The windows the prior of ``method`` scores: the method's own, except that ``discriminator.input =
    'kinematic'`` gives an adversarial method kinematic windows (an ablation)."""
    m = spec(method)
    if m.prior == "adversarial" and discriminator_input == "kinematic":
        return "kinematic"
    return m.prior_input


def prior_input_for(cfg: Configured) -> str | None:
    """``prior_input`` of a config's ``ppo.method`` and ``discriminator.input``."""
    return prior_input(cfg.ppo.method, cfg.discriminator.input)


def dataset_parts_for(cfg: Configured) -> tuple[str, ...]:
    """The dataset parts this config's method needs (``discriminator.input`` taken into account)."""
    m = spec(cfg.ppo.method)
    if m.prior == "adversarial":
        return (f"{prior_input_for(cfg)}_windows",)
    return m.dataset_parts


def markdown_table() -> str:
    """The table as markdown (docs/architecture.md is generated from it by ``adp docs``)."""
    rows = [
        "| method | paper row | prior | prior input | processes (`adp up`) | dataset parts | reward term | "
        "Table III / Fig. 6 | what |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for m in TABLE:
        cells = [
            f"`{m.name}`",
            m.label,
            m.prior,
            m.prior_input or "—",
            ", ".join(m.processes),
            ", ".join(m.dataset_parts) or "—",
            f"`{m.reward_term}`" if m.reward_term else "—",
            "yes" if m.ablations else "—",
            m.doc,
        ]
        rows.append("| " + " | ".join(cells) + " |")
    return "\n".join(rows) + "\n"
