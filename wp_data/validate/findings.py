"""Checks and findings: the vocabulary every validation module speaks.

A check has a stable ID (`CAMERA_SKEW`), a default severity, a scope (raw streams, one
aligned episode, or the whole dataset) and default thresholds. A profile's `validate:`
section overrides them per check ID, e.g.::

    validate:
      CAMERA_SKEW: {tolerance_ms: 10}
      GRIPPER_LAG: {severity: error, max_lag_ms: 150}
      NOOP_STEPS: {enabled: false}

A finding names where the problem is (episode, stream or feature, time or frame range),
what was measured and the threshold it was held to.

The functions that report findings register too (`register_check`, with their scope); the
runner (wp_data.validate.run, camera_sync.check_streams) calls every registered one, so a
new check is its IDs, its function and the decorator, nothing in the runner.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any, Callable, Literal, TypeVar

import numpy as np
from pydantic import ConfigDict

from wp_data.core.errors import UserError

Severity = Literal["info", "warning", "error"]
Scope = Literal["raw", "episode", "dataset"]
SEVERITY_RANK = {"info": 0, "warning": 1, "error": 2}


@dataclass(frozen=True)
class CheckSpec:
    id: str
    severity: Severity
    scope: Scope
    title: str
    defaults: dict[str, Any] = field(default_factory=dict)


CHECKS: dict[str, CheckSpec] = {}


def register(id: str, severity: Severity, scope: Scope, title: str, **defaults: Any) -> str:
    """Declare a check once, at import of the module that runs it; returns the ID."""
    CHECKS[id] = CheckSpec(id, severity, scope, title, defaults)
    return id


@dataclass(frozen=True)
class CheckFunction:
    """A registered check function; see `register_check`."""
    run: Callable[..., Any]
    scope: Scope
    order: int                              # its findings' place among its scope's (ascending)
    check: str | None = None                # skipped when this ID is disabled (None: it asks per ID)
    each_stream: bool = False               # raw: called on each stream, its findings capped
    kinds: tuple[str, ...] | None = None    # raw: the stream kinds it sees (None: every stream)


FUNCTIONS: list[CheckFunction] = []
_F = TypeVar("_F")


def register_check(scope: Scope, order: int, check: str | None = None, each_stream: bool = False,
                   kinds: tuple[str, ...] | None = None) -> Callable[[_F], _F]:
    """Decorator: the runner calls this check function for every target of `scope`.

    raw      fn(stream, cfg, t0_ns, episode, evidence) with each_stream (streams of `kinds`
             with 2 or more messages), else fn(streams, cfg, t0_ns, episode, evidence)
             (the non-empty streams of `kinds`, or every stream) -> findings
    episode  fn(ep, cfg, label, evidence) -> findings, on each aligned episode
    dataset  a `DatasetCheck` class: cls(cfg), `add(ep, label)` per episode, then `finish(run)`
    """
    def add(fn: _F) -> _F:
        FUNCTIONS.append(CheckFunction(fn, scope, order, check, each_stream, kinds))
        return fn
    return add


def registered(scope: Scope) -> list[CheckFunction]:
    """The check functions of `scope`, in report order."""
    return sorted((f for f in FUNCTIONS if f.scope == scope), key=lambda f: f.order)


@dataclass
class DatasetRun:
    """What a dataset-wide check reads at the end, beside the episodes it was given."""
    running: dict                    # feature -> images.RunningStats over every frame
    stats: dict                      # this run's statistics (report.json's `stats`)
    declared: dict | None = None     # the dataset's meta/stats.json (None: none, or a sample)
    baseline: dict | None = None     # a previous report's `stats` (--baseline)
    baseline_name: str | None = None


class DatasetCheck:
    """A dataset-wide check: sees every episode (`add`), reports once at the end (`finish`)."""

    def __init__(self, cfg: "Config"):
        self.cfg = cfg

    def add(self, ep, episode: str) -> None:
        pass

    def finish(self, run: DatasetRun | None = None) -> list["Finding"]:
        raise NotImplementedError


@dataclass
class Finding:
    """One problem a check found: where (episode, stream, time or frames), what was measured, the threshold."""
    __pydantic_config__ = ConfigDict(revalidate_instances="always")   # numpy scalars -> int / float

    check: str
    severity: Severity
    message: str
    episode: str | None = None          # episode label (dataset index or recording file)
    stream: str | None = None           # raw topic or dataset feature key
    t_start_s: float | None = None      # seconds from the episode / recording start
    t_end_s: float | None = None
    frame_start: int | None = None      # frame indices within the episode (inclusive)
    frame_end: int | None = None
    value: float | None = None          # what was measured
    threshold: float | None = None      # what it was held to

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


class Config:
    """Thresholds per check: registered defaults, overridden by the profile's `validate:`.

    Also carries the run-wide settings checks need (horizon, declared fps, conventions).
    """

    def __init__(self, overrides: dict[str, dict[str, Any]] | None = None, *,
                 horizon: int = 10, fps: float | None = None,
                 action_convention: str = "delta", gripper_convention: str = "signed",
                 sample_age_ms: float | None = None,
                 sample_age_per_stream: dict[str, float] | None = None):
        self.overrides = dict(overrides or {})
        unknown = sorted(set(self.overrides) - set(CHECKS))
        if unknown:
            raise UserError(f"profile validate: unknown check ID(s) {', '.join(unknown)}; "
                            f"known: {', '.join(sorted(CHECKS))}")
        for check in self.overrides:
            self.params(check)               # refuse unknown settings now, not mid-run
            self.severity(check)
        self.horizon = horizon
        self.fps = fps
        self.action_convention = action_convention
        self.gripper_convention = gripper_convention
        self.sample_age_ms = sample_age_ms
        self.sample_age_per_stream = dict(sample_age_per_stream or {})
        # gripper roles the profile maps ("state", "command"); None: not known (no profile
        # that maps topics), so the gripper checks use their registered dims
        self.gripper_roles: set[str] | None = None
        # the action's gripper is made from the gripper state (action from state_delta /
        # next_state): a check comparing the two would compare the state with itself
        self.command_from_state = False
        # the action width every episode is held to (ACTION_DIM_MISMATCH): the dataset's
        # declared one, else the first episode's; and who says it, for the message
        self.action_dim: int | None = None
        self.action_dim_from = "the dataset declares"
        # checks that cannot be judged with what the profile and the dataset say -> why
        self.not_judged: dict[str, str] = {}
        self.notes: list[str] = []
        # the gripper command's (open, closed) when the dataset declares it (for the report)
        self.gripper_command_range: tuple[float, float] | None = None

    @classmethod
    def from_profile(cls, profile, horizon: int | None = None) -> "Config":
        overrides = {k: dict(v) for k, v in profile.validate_.items()}
        g = profile.gripper
        if g is not None:   # the aligner appends the gripper to the state, normalised
            opened, closed = {"unit": (0.0, 1.0), "signed": (-1.0, 1.0)}.get(
                g.normalize, (g.open, g.closed))
            for spec in CHECKS.values():
                if "open" in spec.defaults:
                    o = overrides.setdefault(spec.id, {})
                    o.setdefault("open", opened)
                    o.setdefault("closed", closed)
                    o.setdefault("state_dim", -1)
        aligned = bool(profile.cameras or profile.state)
        cfg = cls(overrides, horizon=horizon or 10, fps=profile.fps,
                   action_convention=profile.conventions.action,
                   gripper_convention=profile.conventions.gripper_action,
                   sample_age_ms=profile.align.tolerance_ms if aligned else None,
                   sample_age_per_stream={k: o.tolerance_ms for k, o in profile.align.overrides.items()
                                          if o.tolerance_ms is not None})
        if profile.state:   # topics -> state: the gripper is where the profile puts it, or nowhere
            a = profile.action
            cfg.gripper_roles = ({"state"} if g is not None else set()) | (
                {"command"} if a is not None and (a.source != "command" and g is not None or a.gripper_topic)
                else set())
            cfg.command_from_state = a is not None and a.source != "command" and g is not None
        return cfg

    @classmethod
    def for_dataset(cls, info: dict, profile=None, horizon: int | None = None,
                    needs: dict[str, set[str]] | None = None) -> "Config":
        """The config of a LeRobot dataset (`info`: its meta/info.json): the profile where it
        speaks; where not, the dataset's own conventions (its `wp_data` block, else its
        robot_type's embodiment, else its feature names, see `wp_data.lerobot.conventions`).
        What neither says is not judged, with the reason: a gripper check never reads an arm
        joint because of where LIBERO keeps its finger. `needs`: the gripper signals each
        check reads (`gripper.NEEDS`, passed in: that module imports this one)."""
        from wp_data.lerobot import conventions
        from wp_data.core.profile import Profile
        cfg = cls.from_profile(profile or Profile(), horizon)
        if profile is not None and profile.gripper is not None:
            return cfg      # a recording profile: the aligner put the gripper where from_profile says
        conv = conventions.resolve(info)
        said = profile.conventions.model_fields_set if profile is not None else set()
        if "action" not in said and conv.action:
            cfg.action_convention = conv.action
        if "gripper_action" not in said and conv.gripper_action:
            cfg.gripper_convention = conv.gripper_action
        cfg.notes += [f"{what}: {why}" for what, why in conv.undecided.items() if what.endswith("others")]
        if (conventions.read(info) is None and not info.get("robot_type")
                and not conventions.names_dims(info, conventions.STATE)):
            # nothing to go by (no robot_type, unnamed state): the registered LIBERO layout, as before
            cfg.notes.append("gripper: the dataset declares no robot_type, conventions or state names; the "
                             "gripper checks read LIBERO's layout (state dim -2, 0.04 open .. 0 closed)")
            if conv.command is not None:
                for check in cfg._gripper_checks():
                    cfg.overrides.setdefault(check, {}).setdefault("action_dim", conv.command.index)
            return cfg
        if "action" not in said and conv.action is None and cfg.enabled("ACTION_DELTA_ABSOLUTE"):
            cfg.overrides.setdefault("ACTION_DELTA_ABSOLUTE", {})["enabled"] = False
            cfg.not_judged["ACTION_DELTA_ABSOLUTE"] = ("ACTION_DELTA_ABSOLUTE: not judged: whether actions are "
                                                       f"delta or absolute is not known ({conv.undecided['conventions']})")
        cfg._gripper_from(conv, said, needs or {})
        return cfg

    def _gripper_checks(self) -> list[str]:
        return [c for c, spec in CHECKS.items() if "open" in spec.defaults]

    def _gripper_from(self, conv, said: set[str], needs: dict[str, set[str]]) -> None:
        """Gripper dims and range from the dataset's conventions; each check that lacks a signal
        it reads is not judged (`gripper_roles`), with the reason."""
        why: dict[str, str] = {}
        s, c = conv.state, conv.command
        if s is None:
            why["state"] = conv.undecided.get("gripper state", "no gripper state column")
        elif s.open is None:
            why["state"] = (f"open/closed of {s.name} not known: "
                            f"{conv.undecided.get('conventions', 'the dataset does not say')}")
        # a command in its own range (a 0..100 target) is read where the checks take one
        ranged = c is not None and c.open is not None and "command_open" in CHECKS["GRIPPER_POLARITY"].defaults
        if c is None:
            why["command"] = conv.undecided.get("gripper command", "no gripper command column")
        elif "gripper_action" not in said and conv.gripper_action not in ("signed", "unit") and not ranged:
            why["command"] = (f"{c.name} is a position target in {c.open:g}..{c.closed:g} (gripper_action "
                              "absolute); the gripper checks read signed or unit commands only"
                              if conv.gripper_action == "absolute" else
                              f"the convention of {c.name} is not known: "
                              f"{conv.undecided.get('conventions', 'the dataset does not say')}")
        if c is not None and c.open is not None:
            self.gripper_command_range = (c.open, c.closed)
        self.gripper_roles = {"state", "command"} - set(why)
        for check in self._gripper_checks():
            o = self.overrides.setdefault(check, {})
            told = {"state"} if "state_dim" in o else set()
            told |= {"command"} if "action_dim" in o else set()
            missing = needs.get(check, {"state", "command"}) - self.gripper_roles - told
            if missing and self.enabled(check):
                self.not_judged[check] = f"{check}: not judged: " + "; ".join(
                    f"gripper {m}: {why[m]}" for m in sorted(missing, reverse=True))
                continue
            if s is not None and "state" not in why:
                o.setdefault("state_dim", s.index)
                o.setdefault("open", s.open)
                o.setdefault("closed", s.closed)
            if c is not None and "command" not in why:
                o.setdefault("action_dim", c.index)
                if ranged and conv.gripper_action == "absolute" and "gripper_action" not in said:
                    o.setdefault("command_open", c.open)
                    o.setdefault("command_closed", c.closed)

    def params(self, check: str) -> dict[str, Any]:
        spec = CHECKS[check]
        merged = {**spec.defaults, **self.overrides.get(check, {})}
        bad = sorted(set(merged) - set(spec.defaults) - {"severity", "enabled"})
        if bad:
            raise UserError(f"profile validate.{check}: unknown setting(s) {', '.join(bad)}; "
                            f"known: {', '.join(sorted(spec.defaults) + ['enabled', 'severity'])}")
        return merged

    def enabled(self, check: str) -> bool:
        return bool(self.overrides.get(check, {}).get("enabled", True))

    def severity(self, check: str) -> Severity:
        sev = self.overrides.get(check, {}).get("severity", CHECKS[check].severity)
        if sev not in SEVERITY_RANK:
            raise UserError(f"profile validate.{check}.severity: {sev!r} is not info/warning/error")
        return sev

    def finding(self, check: str, message: str, **where: Any) -> Finding:
        return Finding(check=check, severity=self.severity(check), message=message, **where)


def frame_runs(mask) -> list[tuple[int, int]]:
    """Inclusive (start, end) index ranges where a boolean mask is true."""
    m = np.concatenate([[False], np.asarray(mask, dtype=bool), [False]])
    edges = np.flatnonzero(m[1:] != m[:-1])
    return [(int(a), int(b) - 1) for a, b in zip(edges[::2], edges[1::2])]


def frames_at(ep, a: int, b: int) -> dict:
    """Finding location for frames a..b (inclusive) of an aligned episode: frames and seconds."""
    return dict(frame_start=int(a), frame_end=int(b), t_start_s=round(a / ep.fps, 6),
                t_end_s=round(b / ep.fps, 6))


def index_list(text: str) -> list[int]:
    """Parse a profile setting like "0,1,2" (profile values are scalars) into indices."""
    return [int(p) for p in str(text).split(",") if p.strip()]


def indices(values) -> str:
    """Indices (numpy ints or not) as a message shows them: "[0, 3]", never "[np.int64(0), ...]"."""
    return "[" + ", ".join(str(int(v)) for v in values) + "]"


def capped(found: list[Finding], limit: int = 20) -> list[Finding]:
    """Keep the first `limit` findings of one check on one stream, then one that counts the rest."""
    if len(found) <= limit:
        return found
    rest = found[limit:]
    last = rest[0]
    more = Finding(check=last.check, severity=last.severity, episode=last.episode,
                   stream=last.stream, t_start_s=last.t_start_s, t_end_s=rest[-1].t_end_s,
                   frame_start=last.frame_start, frame_end=rest[-1].frame_end,
                   value=float(len(rest)), threshold=last.threshold,
                   message=f"{len(rest)} more like the above (from here to the end of the range)")
    return found[:limit] + [more]
