"""Every key expression and every message of the bus, in one place. Data only: dataclasses, key helpers and
`encode` / `decode`.

Keys live under a run prefix, `hexapod/<run>/...`, so two runs sharing one router never mix:

    hexapod/<run>/worker/<wid>            queryable of one feasibility worker (one key per worker: Zenoh does
                                          not load-balance, the dispatcher picks the worker); a get carries a
                                          `FeasibilityRequest` or a `FeasibilityBatch`
    hexapod/<run>/alive/worker/<wid>      liveliness token of that worker
    hexapod/<run>/weights                 learner → actors, put of `Weights`
    hexapod/<run>/weights/latest          learner's queryable answering the newest `Weights` (late joiners)
    hexapod/<run>/rollouts/<actor>        actor → learner, put of `RolloutBatch` (congestion control BLOCK)
    hexapod/<run>/metrics/<role>/<id>     any role, put of `Metrics` about once a second (role "ledger": an
                                          actor's frames shipped, before each rollout put; role "launcher":
                                          the launcher's restart counts)
    hexapod/<run>/status/<role>/<id>      any role, put of `Status` on state changes
    hexapod/<run>/control/workers         operator → launcher, put of `Scale` (deploy.scale): pool size
    hexapod/<run>/planner/<pid>           queryable of one planner (deploy.planner); a get carries a
                                          `PlanRequest`, the reply is a `PlanReply` or an `ErrorReply`
    hexapod/<run>/alive/planner/<pid>     liveliness token of that planner

A message on the wire is a msgpack map `{"type": <TYPE>, "v": SCHEMA_VERSION, <fields>...}` (see
`common.codec`). `decode` checks the size cap of the expected types (`MAX_BYTES`) before unpacking, then that
the type is known (and expected), the version is equal, every field is present, no unknown field is, and each has
the right type and shape; anything else raises `ProtocolError`.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field, fields
from typing import Any, Callable

import numpy as np

from common.codec import ProtocolError, packb, to_numpy, to_torch, unpackb
from common.transition import ARRAY_SHAPES, FeasibilityResult, Reason, Stage, TransitionRequest

__all__ = [
    "SCHEMA_VERSION", "ProtocolError", "keys", "FeasibilityRequest", "FeasibilityBatch", "FeasibilityReply", "ErrorReply", "Weights",
    "RolloutBatch", "Metrics", "Status", "Scale", "PlanRequest", "PlanReply", "PLAN_STATUSES", "encode", "decode",
    "MESSAGE_TYPES",
]

SCHEMA_VERSION = 6
"""Bumped whenever a message's fields or the values they may hold change; peers with another version are
rejected, not misread. 3: `Weights.learner` (the learner's incarnation). 4: a reply's stage may be
"refutation". 5: `FeasibilityRequest.closed_form_tried`. 6: a transition's `leg_wrench`. (New message types,
such as the planner's, leave the others as they were.)"""

ROOT = "hexapod"

_NAME = re.compile(r"^[A-Za-z0-9_.\-]+$")


def _name(what: str, value) -> str:
    s = str(value)
    if not _NAME.match(s):
        raise ValueError(f"{what} {value!r} must be non-empty and use only letters, digits, '_', '.', '-'")
    return s


def _name_or_glob(what: str, value) -> str:
    return value if value in ("*", "**") else _name(what, value)


class keys:
    """Key-expression builders. `run`, ids and roles are plain names (no '/', '*', '$', '?', '#')."""

    @staticmethod
    def prefix(run: str) -> str:
        return f"{ROOT}/{_name('run', run)}"

    @staticmethod
    def worker(run: str, wid: str) -> str:
        """Queryable key of worker `wid`."""
        return f"{keys.prefix(run)}/worker/{_name('worker id', wid)}"

    @staticmethod
    def worker_liveliness(run: str, wid: str) -> str:
        """Liveliness token key of worker `wid`."""
        return f"{keys.prefix(run)}/alive/worker/{_name('worker id', wid)}"

    @staticmethod
    def workers_liveliness(run: str) -> str:
        """Liveliness key expression matching every worker of the run."""
        return f"{keys.prefix(run)}/alive/worker/*"

    @staticmethod
    def worker_id(liveliness_key) -> str:
        """Worker id from a liveliness token key (the last chunk)."""
        return str(liveliness_key).rsplit("/", 1)[-1]

    @staticmethod
    def weights(run: str) -> str:
        return f"{keys.prefix(run)}/weights"

    @staticmethod
    def latest_weights(run: str) -> str:
        return f"{keys.prefix(run)}/weights/latest"

    @staticmethod
    def rollouts(run: str, actor: str = "*") -> str:
        """Put key of actor `actor`; the default "*" is the learner's subscription."""
        return f"{keys.prefix(run)}/rollouts/{_name_or_glob('actor id', actor)}"

    @staticmethod
    def metrics(run: str, role: str = "*", id: str = "*") -> str:
        """Put key of one process's metrics; with the default globs, the subscription to all of them."""
        return f"{keys.prefix(run)}/metrics/{_name_or_glob('role', role)}/{_name_or_glob('id', id)}"

    @staticmethod
    def status(run: str, role: str = "*", id: str = "*") -> str:
        return f"{keys.prefix(run)}/status/{_name_or_glob('role', role)}/{_name_or_glob('id', id)}"

    @staticmethod
    def planner(run: str, pid: str) -> str:
        """Queryable key of planner `pid`."""
        return f"{keys.prefix(run)}/planner/{_name('planner id', pid)}"

    @staticmethod
    def planner_liveliness(run: str, pid: str = "*") -> str:
        """Liveliness token key of planner `pid`; the default "*" matches every planner of the run."""
        return f"{keys.prefix(run)}/alive/planner/{_name_or_glob('planner id', pid)}"

    @staticmethod
    def control_workers(run: str) -> str:
        """Where an operator asks the run's launcher for another pool size (`Scale`)."""
        return f"{keys.prefix(run)}/control/workers"


# ----- field checkers: value → None, or raise ProtocolError(field-relative message) --------------------------------
Check = Callable[[Any], None]


def _fail(msg: str):
    raise ProtocolError(msg)


def _is_int(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _int(x):
    _is_int(x) or _fail(f"expected int, got {type(x).__name__}")


def _nonneg_int(x):
    _int(x)
    x >= 0 or _fail(f"expected int >= 0, got {x}")


def _float(x):
    (_is_int(x) or isinstance(x, float)) or _fail(f"expected float, got {type(x).__name__}")


def _bool(x):
    isinstance(x, bool) or _fail(f"expected bool, got {type(x).__name__}")


def _str(x):
    isinstance(x, str) or _fail(f"expected str, got {type(x).__name__}")


def _rid(x):
    (_is_int(x) or isinstance(x, str)) or _fail(f"expected int or str request id, got {type(x).__name__}")


def _opt(check: Check) -> Check:
    def c(x):
        if x is not None:
            check(x)

    return c


def _array(shape: tuple | None = None, kind: str = "biuf", ndim_min: int = 0) -> Check:
    """An ndarray whose dtype kind is in `kind`, with `shape` (None entries are free) or at least `ndim_min` dims."""

    def c(x):
        isinstance(x, np.ndarray) or _fail(f"expected array, got {type(x).__name__}")
        x.dtype.kind in kind or _fail(f"expected dtype kind in {kind!r}, got {x.dtype}")
        if shape is not None:
            ok = x.ndim == len(shape) and all(s is None or s == n for s, n in zip(shape, x.shape))
            ok or _fail(f"expected shape {shape}, got {x.shape}")
        x.ndim >= ndim_min or _fail(f"expected at least {ndim_min} dims, got shape {x.shape}")

    return c


def _dict_of(check: Check, nonempty: bool = False) -> Check:
    def c(x):
        isinstance(x, dict) or _fail(f"expected map, got {type(x).__name__}")
        (x or not nonempty) or _fail("expected a non-empty map")
        for k, v in x.items():
            isinstance(k, str) or _fail(f"expected str keys, got {type(k).__name__}")
            _at(k, check, v)

    return c


def _list_of(check: Check, n_min: int, n_max: int) -> Check:
    def c(x):
        isinstance(x, list) or _fail(f"expected list, got {type(x).__name__}")
        n_min <= len(x) <= n_max or _fail(f"expected {n_min} to {n_max} items, got {len(x)}")
        for i, v in enumerate(x):
            _at(f"[{i}]", check, v)

    return c


def _scalar(x):
    (isinstance(x, (bool, int, float, str)) or x is None) or _fail(f"expected scalar, got {type(x).__name__}")


def _record(spec: dict[str, Check]) -> Check:
    """A map with exactly the keys of `spec`."""

    def c(x):
        isinstance(x, dict) or _fail(f"expected map, got {type(x).__name__}")
        for k, check in spec.items():
            k in x or _fail(f"missing field {k!r}")
            _at(k, check, x[k])
        extra = set(x) - set(spec)
        extra and _fail(f"unknown fields {sorted(extra)}")

    return c


def _at(name: str, check: Check, value):
    """Run a check and prefix its error with the field path."""
    try:
        check(value)
    except ProtocolError as e:
        raise ProtocolError(f"{name}: {e}") from None


def _one_of(values) -> Check:
    def c(x):
        x in values or _fail(f"expected one of {sorted(values)}, got {x!r}")

    return c


TRANSITION_SPEC = {
    **{k: _array(shape, "iuf") for k, shape in ARRAY_SHAPES.items()}, "stance_tripod": _one_of({0, 1}),
    "duration": _float, "leg_wrench": _array((None, 9), "iuf"),
}
"""Shape of `TransitionRequest.as_dict()` on the wire."""
RESULT_SPEC = {
    "feasible": _bool, "reason": lambda x: (_str(x), _one_of({r.value for r in Reason})(x)),
    "solve_time": _float, "iterations": _int, "message": _str,
    "stage": lambda x: (_str(x), _one_of({s.value for s in Stage})(x)), "margin": _opt(_float),
}
"""Shape of `FeasibilityResult.as_dict()` on the wire."""


# ----- messages ------------------------------------------------------------------------------------------------------
def wire(check: Check, **default):
    """A message field with its wire check (dataclass field metadata); `default=` / `default_factory=` as for
    `dataclasses.field`. A message's fields and their checks are declared once, here."""
    return field(metadata={"check": check}, **default)


def spec(cls) -> dict[str, Check]:
    """Field name → wire check of a message class."""
    return {f.name: f.metadata["check"] for f in fields(cls)}


@dataclass
class FeasibilityRequest:
    """Actor → worker (payload of a `get` on `keys.worker`). Ask the TFM about one transition."""

    TYPE = "feas_req"

    request_id: int | str = wire(_rid)
    """Caller's id; echoed in the reply so that retries and late duplicates can be matched."""
    transition: dict = wire(_record(TRANSITION_SPEC))
    """`TransitionRequest.as_dict()`."""
    attempt: int = wire(_nonneg_int, default=0)
    """0 for the first dispatch, +1 for each retry."""
    closed_form_tried: bool = wire(_bool, default=False)
    """The sender's `TFM.pre_decide` (an actor's, certificate on) found no closed-form witness for this request, so
    the worker starts at the path profiles. A hint that saves the worker's time only: a false one can cost the
    sender a witness (a verdict left to the NLP), never a wrong "feasible"."""

    @classmethod
    def of(cls, request_id, request: TransitionRequest, attempt: int = 0,
           closed_form_tried: bool = False) -> "FeasibilityRequest":
        return cls(request_id, request.as_dict(), attempt, bool(closed_form_tried))

    def transition_request(self) -> TransitionRequest:
        return TransitionRequest.from_dict(self.transition)


@dataclass
class FeasibilityBatch:
    """Actor → worker: several `FeasibilityRequest`s in one `get` (a dispatcher with `batch` > 1), so the bus
    pays its per-query cost once for all of them. The worker answers each on the same query with its own reply
    (a `FeasibilityReply`, or an `ErrorReply` carrying its id); an `ErrorReply` without an id ("busy",
    "malformed") answers the whole batch."""

    TYPE = "feas_batch"
    MAX_REQUESTS = 64

    requests: list = wire(_list_of(_record(spec(FeasibilityRequest)), 1, MAX_REQUESTS))
    """The fields of each `FeasibilityRequest` (maps); `items()` gives the messages."""

    @classmethod
    def of(cls, messages: list[FeasibilityRequest]) -> "FeasibilityBatch":
        return cls([{f.name: getattr(m, f.name) for f in fields(m)} for m in messages])

    def items(self) -> list[FeasibilityRequest]:
        return [FeasibilityRequest(**d) for d in self.requests]


@dataclass
class FeasibilityReply:
    """Worker → actor (reply to a `FeasibilityRequest`)."""

    TYPE = "feas_rep"

    request_id: int | str = wire(_rid)
    result: dict = wire(_record(RESULT_SPEC))
    """`FeasibilityResult.as_dict()`."""
    worker_id: str = wire(_str)

    @classmethod
    def of(cls, request_id, result: FeasibilityResult, worker_id: str) -> "FeasibilityReply":
        return cls(request_id, result.as_dict(), str(worker_id))

    def feasibility_result(self) -> FeasibilityResult:
        return FeasibilityResult.from_dict(self.result)


@dataclass
class ErrorReply:
    """Worker → actor via `query.reply_err`: the request was not answered with a result."""

    TYPE = "error"
    CODES = ("malformed", "busy", "internal")

    request_id: int | str | None = wire(_opt(_rid))
    """None when the request was too malformed to read its id."""
    code: str = wire(_one_of(set(CODES)))
    """"malformed" (do not retry: the request itself is wrong), "busy" (retry elsewhere), "internal" (worker
    bug; retry elsewhere)."""
    message: str = wire(_str)
    worker_id: str = wire(_str)


PLAN_INVALID = ("invalid_field", "invalid_start", "invalid_target")
"""The statuses of input that cannot be planned on: their replies carry no plan."""
PLAN_STATUSES = ("ok", "partial", "no_solution", *PLAN_INVALID, "timeout")
"""A plan's status (deploy.planning documents each)."""
MAX_PLAN_BUDGET_S = 600.0
"""Longest planning budget a request may ask for."""
MAX_FIELD_PILES = 3000
"""Most piles a `PlanRequest` may carry (common.field.MAX_PILES)."""


def _budget(x):
    _float(x)
    0 < x <= MAX_PLAN_BUDGET_S or _fail(f"expected a budget in (0, {MAX_PLAN_BUDGET_S:g}] s, got {x}")


def _piles(x):
    _array((None, 3), "iuf")(x)
    len(x) <= MAX_FIELD_PILES or _fail(f"at most {MAX_FIELD_PILES} piles, got {len(x)}")


@dataclass
class PlanRequest:
    """Client → planner (payload of a `get` on `keys.planner`): plan on this field from start to target.

    Only the shape is checked here; whether the field, start and target make sense is the planner's verdict
    (a `PlanReply` with status invalid_field / invalid_start / invalid_target and the reason)."""

    TYPE = "plan_req"

    request_id: int | str = wire(_rid)
    piles: np.ndarray = wire(_piles)
    """(n, 3) pile tops, metres, world frame (common.field)."""
    bounds: list | None = wire(_opt(_list_of(_float, 4, 4)))
    """[x_min, x_max, y_min, y_max] (m), or None: the piles' extent plus a margin (common.field)."""
    start: list = wire(_list_of(_float, 2, 2))
    """[x, y] (m): where the CoM starts."""
    target: list = wire(_list_of(_float, 2, 3))
    """[x, y] or [x, y, radius] (m): the target area (default radius EnvConfig.target_radius)."""
    budget_s: float = wire(_budget)
    """Seconds the planner may spend on it, from when it takes the request."""
    search: bool = wire(_bool, default=True)
    """Search (sampled rollouts) when the deterministic rollout fails."""
    seed: int = wire(_nonneg_int, default=0)
    """Seed of the search's samples."""


def _check_plan_reply(m: "PlanReply"):
    (m.plan is None) == (m.status in PLAN_INVALID) or _fail(
        f"plan: a {m.status!r} reply {'has' if m.plan is None else 'must not have'} a plan")


@dataclass
class PlanReply:
    """Planner → client (reply to a `PlanRequest`)."""

    TYPE = "plan_rep"
    CHECK = _check_plan_reply

    request_id: int | str = wire(_rid)
    status: str = wire(_one_of(set(PLAN_STATUSES)))
    reason: str = wire(_str)
    """Why this status, in words (for invalid_*: what is wrong with the input)."""
    summary: dict = wire(_dict_of(_scalar))
    """deploy.planning.summary_line: steps, planning_s, final_dist_mm, the policy chosen, ..."""
    plan: str | None = wire(_opt(_str))
    """The plan document (common.plan schema 2 plus status), as JSON text; None for invalid input."""
    planner_id: str = wire(_str)


@dataclass
class Weights:
    """Learner → actors on `keys.weights` (and `keys.latest_weights`): a flat state dict."""

    TYPE = "weights"

    version: int = wire(_nonneg_int)
    """Learner's policy version (number of optimiser phases); stamped on every frame acted with it."""
    state: dict = wire(_dict_of(_array(kind="biuf"), nonempty=True))
    """name → array (numpy on encode or decode, torch when decoded with tensors="torch")."""
    learner: int = wire(_nonneg_int, default=0)
    """Incarnation of the learner process (random per process). Another value means the learner restarted: its
    versions start again from its checkpoint, and frames acted with the old learner's weights are stale."""


def _check_rollout(m: "RolloutBatch"):
    T = m.policy_version.shape[0]
    for k, v in m.frames.items():
        v.ndim >= 1 and v.shape[0] == T or _fail(f"frames.{k}: leading dim must be {T} frames, got {v.shape}")
    m.field_index.shape == (T,) or _fail(f"field_index: expected shape ({T},), got {m.field_index.shape}")
    F = {v.shape[0] for v in m.fields.values()}
    len(F) == 1 or _fail(f"fields: arrays disagree on the number of fields {sorted(F)}")
    (F,) = F
    T == 0 or (m.field_index.min() >= 0 and m.field_index.max() < F) or _fail(f"field_index: out of [0, {F})")


@dataclass
class RolloutBatch:
    """Actor → learner on `keys.rollouts(run, actor)`: T frames, and the pile fields of their episodes once.

    Frame t was played on field `fields[...][field_index[t]]`, acting with `policy_version[t]`.
    """

    TYPE = "rollout"
    CHECK = _check_rollout

    actor_id: str = wire(_str)
    seq: int = wire(_nonneg_int)
    """Per-actor batch counter from 0; a gap means a lost batch."""
    policy_version: np.ndarray = wire(_array((None,), "iu"))
    """(T,) int: learner version of the weights each frame was acted with."""
    frames: dict = wire(_dict_of(_array(kind="biuf", ndim_min=1), nonempty=True))
    """name → (T, ...) array (obs, action, log-prob, reward, done, ...)."""
    fields: dict = wire(_dict_of(_array(kind="biuf", ndim_min=1), nonempty=True))
    """name → (F, ...) array: the F distinct pile fields of these frames (e.g. padded piles and masks)."""
    field_index: np.ndarray = wire(_array((None,), "iu"))
    """(T,) int in [0, F): which field each frame belongs to."""
    info: dict = wire(_dict_of(_scalar), default_factory=dict)
    """Free scalars (episode returns, env kind, ...)."""


@dataclass
class Metrics:
    """Any role → `keys.metrics(run, role, id)`, about once a second."""

    TYPE = "metrics"

    role: str = wire(_str)
    id: str = wire(_str)
    time: float = wire(_float)
    """Wall clock (s since the epoch) of the measurement."""
    values: dict = wire(_dict_of(_scalar))
    """name → scalar, SI units (seconds, not milliseconds); the names of each role in METRIC_NAMES."""

    @classmethod
    def of(cls, role: str, id: str, values: dict) -> "Metrics":
        """A producer's Metrics, stamped now; names METRIC_NAMES does not declare for `role` raise ValueError."""
        import time

        unknown = undeclared_metrics(role, values)
        if unknown:
            raise ValueError(f"{role} metrics {sorted(unknown)} are not declared in common.protocol.METRIC_NAMES")
        return cls(role, id, time.time(), values)


METRIC_NAMES: dict[str, tuple[frozenset, tuple[str, ...]]] = {
    "learner": (frozenset({
        "env_steps", "total_steps", "updates", "version", "segments_received", "frames_received", "buffered",
        "dropped_lag", "duplicates", "gaps", "workers_alive", "actors_reporting", "env_steps_s", "success_rate",
        "episode_reward", "episodes", "policy_lag_mean", "stale", "learner", "checkpoint_failures",
        "train_steps_s", "steady_steps", "steady_s"}), ("refused_",)),
    "actor": (frozenset({
        "env_steps", "env_steps_s", "episodes_s", "segments_s", "feasibility_requests_s", "inferences_s",
        "infer_share", "version", "in_flight", "pool_pending", "incarnation", "discarded_frames",
        "throttle_releases"}),
        ("refused_", "dispatcher_")),
    "worker": (frozenset({
        "served", "errors", "rejected_busy", "window", "window_served", "window_errors", "busy_fraction",
        "solve_p50", "solve_p95", "queue"}), ("refused_",)),
    "ledger": (frozenset({"incarnation", "frames_shipped", "env_steps"}), ()),
    "launcher": (frozenset({"given_up"}), ("restarts_",)),
    "planner": (frozenset({
        "served", "errors", "rejected_busy", "window", "window_served", "window_errors", "busy_fraction",
        "solve_p50", "solve_p95", "queue"}), ("refused_", "status_")),
}
"""The names of `Metrics.values` each role puts, with the prefixes of its families of names (refused_<family>:
refused messages; dispatcher_<counter>: the actor's dispatcher totals; restarts_<role>: the launcher's;
status_<status>: a planner's replies by plan status; a planner's solve_p50 / solve_p95 are its request latencies). The
learner, deploy.local and deploy.status read these names; `Metrics.of` refuses any other, so a name is typed
here once and a producer cannot drift from its readers. (`Metrics(...)` itself stays unchecked: receivers treat
every message as untrusted and ignore names they do not know.)"""


def undeclared_metrics(role: str, values: dict) -> list[str]:
    """The names in `values` that METRIC_NAMES does not declare for `role` (empty: all declared)."""
    names, prefixes = METRIC_NAMES.get(role, (frozenset(), ()))
    return [k for k in values if k not in names and not k.startswith(prefixes)]


@dataclass
class Status:
    """Any role → `keys.status(run, role, id)` on state changes ("ready", "stopping", ...)."""

    TYPE = "status"

    role: str = wire(_str)
    id: str = wire(_str)
    time: float = wire(_float)
    state: str = wire(_str)
    detail: dict = wire(_dict_of(_scalar), default_factory=dict)


@dataclass
class Scale:
    """Operator → `keys.control_workers(run)`: the launcher (deploy.local) runs this many workers from now on."""

    TYPE = "scale"

    workers: int = wire(_nonneg_int)
    sender: str = wire(_str)
    """Who asked (user@host), for the launcher's log."""
    time: float = wire(_float)


MESSAGE_TYPES = {
    c.TYPE: c for c in (FeasibilityRequest, FeasibilityBatch, FeasibilityReply, ErrorReply, Weights, RolloutBatch,
                        Metrics, Status, Scale, PlanRequest, PlanReply)
}
"""Wire type name → message class."""

_KiB, _MiB = 1 << 10, 1 << 20
MAX_BYTES = {"feas_req": 16 * _KiB, "feas_batch": 64 * 16 * _KiB, "feas_rep": 16 * _KiB, "error": 16 * _KiB, "weights": 64 * _MiB,
             "rollout": 32 * _MiB, "metrics": 64 * _KiB, "status": 64 * _KiB, "scale": 4 * _KiB,
             "plan_req": 256 * _KiB, "plan_rep": 32 * _MiB}
"""Largest encoded size of each message type, checked before a payload is unpacked. Measured: a request or
reply ~0.6 kB, the default policy's weights 0.77 MB, a 64-frame rollout segment of a 1200-pile field well under
1 MB, metrics ~1 kB, a plan request of 3,000 piles 73 kB, a plan reply ~20 kB per transition (a 300-step plan
~6 MB); the caps leave room for larger policies and segments."""


def _validate(cls, d: dict):
    _record(spec(cls))(d)
    msg = cls(**d)
    extra = getattr(cls, "CHECK", None)
    if extra is not None:
        extra(msg)
    return msg


def encode(msg) -> bytes:
    """Validate a message dataclass and encode it (torch tensors allowed wherever arrays are)."""
    cls = type(msg)
    if MESSAGE_TYPES.get(getattr(cls, "TYPE", None)) is not cls:
        raise ProtocolError(f"not a message type: {cls.__name__}")
    d = to_numpy({f.name: getattr(msg, f.name) for f in fields(msg)})
    try:
        _validate(cls, d)
    except ProtocolError as e:
        raise ProtocolError(f"cannot encode {cls.TYPE}: {e}") from None
    out = packb({"type": cls.TYPE, "v": SCHEMA_VERSION, **d})
    if len(out) > MAX_BYTES[cls.TYPE]:  # the receiver would refuse it: say so here
        raise ProtocolError(f"cannot encode {cls.TYPE}: {len(out)} bytes, over its {MAX_BYTES[cls.TYPE]}-byte cap")
    return out


def decode(buf, expect=None, tensors: str = "numpy"):
    """Decode and validate one message.

    expect: a message class or tuple of them; another type raises ProtocolError. tensors: "numpy" or "torch".
    A payload larger than MAX_BYTES of every type it may be raises ProtocolError before it is unpacked.
    """
    allowed = None if expect is None else (expect if isinstance(expect, tuple) else (expect,))
    cap = max(MAX_BYTES[c.TYPE] for c in (allowed or MESSAGE_TYPES.values()))
    if len(buf) > cap:
        raise ProtocolError(f"payload of {len(buf)} bytes is over the {cap}-byte cap of "
                            f"{'/'.join(c.TYPE for c in allowed) if allowed else 'any message'}")
    d = unpackb(buf)
    if not isinstance(d, dict):
        raise ProtocolError(f"message must be a map, got {type(d).__name__}")
    t, v = d.pop("type", None), d.pop("v", None)
    cls = MESSAGE_TYPES.get(t) if isinstance(t, str) else None
    if cls is None:
        raise ProtocolError(f"unknown message type {t!r}")
    if v != SCHEMA_VERSION:
        raise ProtocolError(f"{t}: schema version {v!r}, this process speaks {SCHEMA_VERSION}")
    if allowed is not None:
        if cls not in allowed:
            raise ProtocolError(f"expected {'/'.join(c.TYPE for c in allowed)}, got {t}")
    if len(buf) > MAX_BYTES[t]:
        raise ProtocolError(f"{t}: {len(buf)} bytes, over its {MAX_BYTES[t]}-byte cap")
    try:
        msg = _validate(cls, d)
    except ProtocolError as e:
        raise ProtocolError(f"{t}: {e}") from None
    if tensors == "torch":
        for f in fields(msg):
            setattr(msg, f.name, to_torch(getattr(msg, f.name)))
    return msg
