"""Labelled parameters: which copy of each term every sighting sees (docs/joint.md).

A problem is sessions x instruments x labelled parameters. :class:`Plan` says which labelled
parameters there are (``tilt_bow@T1``, ``droll#2``, or plain names) and, for every sighting,
the label of each term of the model; :meth:`Plan.layout` turns that into the
:class:`inscal_fg.graph.ParamLayout` the factor graph is built on. A single session is the
one-group plan whose labels are the model's parameter names (:meth:`Plan.single`);
:func:`plan_params` plans several sessions and instruments. The one solver
(:func:`inscal_fg.factors.solve_problem`) takes a plan.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..inputs.session import Session
from ..model.frames import INS_PARAMS, LATENCY, Model
from ..plumbing.errors import InputError
from .graph import ParamLayout, SightingData, param_key

INSTRUMENT_COLUMN = "instrument"
INSTRUMENT_NAME = re.compile(r"[A-Za-z0-9_.\-]{1,40}")
_LABEL = re.compile(r"^([^@#]+)(?:@([A-Za-z0-9_.\-]+))?(?:#(\d+))?$")


def instrument_labels(session: Session) -> np.ndarray | None:
    """The ``instrument`` column of a session as text (N,), or None when the session has none.
    InputError (file, row, column) for an empty or unusable name."""
    got = instrument_codes(session)
    if got is None:
        return None
    codes, names = got
    return np.array(names, dtype=object)[codes]


def instrument_codes(session: Session) -> tuple[np.ndarray, list[str]] | None:
    """The ``instrument`` column as codes (N,) into its names (in the order they first
    appear; a name may stand twice when two cells spell it differently, e.g. ``1`` and
    ``1.0``), or None without the column. Each distinct cell is read once (a 10^6-row
    session has a few distinct names). InputError (file, row, column) at the first row whose
    name is empty or unusable."""
    extra = session.extra
    if extra is None or INSTRUMENT_COLUMN not in extra.columns:
        return None
    codes, uniques = extra[INSTRUMENT_COLUMN].factorize(use_na_sentinel=False)
    codes = np.asarray(codes, dtype=np.intp)
    names = []
    for u, cell in enumerate(uniques):
        if isinstance(cell, float) and math.isfinite(cell) and cell == int(cell):
            cell = int(cell)  # a numeric column ("1", "2") was read as numbers
        text = "" if cell is None or (isinstance(cell, float) and math.isnan(cell)) else str(cell)
        text = text.strip()
        if not INSTRUMENT_NAME.fullmatch(text):
            row = session.row[int(np.argmax(codes == u))]
            raise InputError(
                f"{session.path or 'session'}:{int(row)}:{INSTRUMENT_COLUMN}: "
                f"{'empty' if not text else repr(text)} is not an instrument name; use 1-40 "
                "letters, digits, '_', '.' or '-' (e.g. T1)"
            )
        names.append(text)
    return codes, names


def has_instruments(session: Session) -> bool:
    """True when the session has an ``instrument`` column (then names are qualified)."""
    return session.extra is not None and INSTRUMENT_COLUMN in session.extra.columns


def split_label(label: str) -> tuple[str, str | None, int | None]:
    """``"c@T1#2"`` -> ``("c", "T1", 2)``; unqualified parts are None."""
    m = _LABEL.match(label)
    if not m:
        raise InputError(f"{label!r} is not a parameter name (NAME, NAME@INSTRUMENT, NAME#N)")
    return m.group(1), m.group(2), int(m.group(3)) if m.group(3) else None


def make_label(name: str, instrument: str | None, session: int | None) -> str:
    return name + (f"@{instrument}" if instrument else "") + (f"#{session}" if session else "")


@dataclass
class Plan:
    """Which labelled parameters a joint problem has and which copy each sighting sees.

    ``labels[q]`` = ``(base name, instrument or None, session number or None)``;
    ``copy[j]`` (N,) int: the label position of base parameter j for each sighting (-1 where the
    sighting's instrument does not estimate that term)."""

    model: Model
    names: list[str]
    parts: list[tuple[str, str | None, int | None]]
    copy: list[np.ndarray]
    instruments: list[str | None]
    n_sessions: int
    offsets: list[int] = field(default_factory=list)
    """Index of each session's first sighting in the combined data (and the total last)."""
    group: np.ndarray | None = None
    """(N,) int: each sighting's (session, instrument) group (None: one group). The sightings
    of one group see the same labels."""

    def group_order(self) -> np.ndarray | None:
        """The sightings ordered by group, stably (the sessions stay one after another, each
        session's groups one after another): None when they already are. A chunk factor
        whose sightings see the same labels evaluates the model at one parameter vector,
        not at one per sighting (:meth:`inscal_fg.graph.ParamLayout.chunk_map`)."""
        g = self.group
        if g is None or g.size < 2 or not np.any(g[1:] < g[:-1]):
            return None
        return np.argsort(g, kind="stable")

    @property
    def k(self) -> int:
        return len(self.names)

    @classmethod
    def single(cls, model: Model, n: int) -> Plan:
        """The plan of one session without instruments: the labels are ``model.params`` and
        every sighting sees label j for term j (the copies are zero-stride views: no memory)."""
        return cls(
            model=model,
            names=list(model.params),
            parts=[(nm, None, None) for nm in model.params],
            copy=[np.broadcast_to(np.int64(j), (n,)) for j in range(model.k)],
            instruments=[None],
            n_sessions=1,
            offsets=[0, n],
        )

    def labels_of(self, j: int) -> list[int]:
        """The label positions of term j (``model.params[j]``): its copies, in label order."""
        base = self.model.params[j]
        return [q for q, part in enumerate(self.parts) if part[0] == base]

    def layout(self) -> ParamLayout:
        """The :class:`ParamLayout` of the labels: key ``p{q}`` (:func:`param_key`, as a single
        session's) for label q; a term with one copy for every sighting is a constant index."""
        keys = [param_key(q) for q in range(self.k)]
        index: list[Any] = []
        weight: list[Any] = []
        prior_keys: list[list[int]] = []
        for j, cp in enumerate(self.copy):
            labels = self.labels_of(j)
            if len(labels) == 1 and (cp.strides == (0,) or cp.size == 0 or cp.min() >= 0):
                index.append(labels[0])
                weight.append(1.0)
            else:
                index.append(np.where(cp >= 0, cp, 0).astype(int)[:, None])
                weight.append((cp >= 0).astype(float)[:, None])
            prior_keys.append(labels)
        return ParamLayout(
            model=self.model,
            keys=keys,
            labels=list(self.names),
            index=index,
            weight=weight,
            prior_keys=prior_keys,
        )

    def expand(self, name: str, what: str) -> list[int]:
        """Label positions an option's name means: an exact label, or an unqualified (or
        partly qualified) name standing for every copy that matches."""
        if name in self.names:
            return [self.names.index(name)]
        base, inst, sess = split_label(name)
        hits = [
            q
            for q, (b, i, s) in enumerate(self.parts)
            if b == base and (inst is None or i == inst) and (sess is None or s == sess)
        ]
        if not hits:
            raise InputError(
                f"{what} {name!r}: no such estimated parameter; estimated: {' '.join(self.names)}"
            )
        return hits


def plan_params(
    sessions: Sequence[Session],
    model: Model,
    *,
    per_session: Sequence[str] = (),
    shared: Sequence[str] = (),
    qualified_params: Sequence[str] = (),
) -> Plan:
    """The labelled parameters of ``model`` over ``sessions`` (see the module docstring).

    ``qualified_params``: names of ``--params`` given with an instrument (``c@T2``): that term
    for that instrument only (its base name must be in ``model.params``)."""
    # the INS time delay is the INS's (its time stamps against the theodolites'): like the INS
    # terms, one per session (one INS) by default, shared with --shared, never per instrument
    ins = set(INS_PARAMS[model.ins_model]) | {LATENCY}
    for nm in list(per_session) + list(shared):
        if nm not in model.params:
            raise InputError(
                f"--per-session/--shared {nm!r}: not an estimated parameter "
                f"({' '.join(model.params)})"
            )
    both = set(per_session) & set(shared)
    if both:
        raise InputError(f"--per-session and --shared both name {sorted(both)}; name each once")
    coded = [instrument_codes(s) for s in sessions]
    any_inst = any(c is not None for c in coded)
    instruments: list[str | None] = []
    inst_idx = []  # per session: each sighting's position in `instruments`
    for s, got in zip(sessions, coded, strict=True):
        codes, local = (
            (np.zeros(s.n, dtype=np.intp), ["default" if any_inst else None] if s.n else [])
            if got is None
            else got
        )
        where = []
        for name in local:
            if name not in instruments:
                instruments.append(name)
            where.append(instruments.index(name))
        inst_idx.append(np.asarray(where, dtype=np.intp)[codes] if s.n else codes)
    only: dict[str, set[str]] = {}
    for text in qualified_params:
        base, inst, sess = split_label(text)
        if sess is not None or inst is None or base not in model.params or base in ins:
            raise InputError(
                f"--params {text!r}: qualify a theodolite term with an instrument only (NAME@INSTR)"
            )
        if inst not in instruments:
            raise InputError(
                f"--params {text!r}: no instrument {inst!r} in the sessions "
                f"({' '.join(str(i) for i in instruments)})"
            )
        only.setdefault(base, set()).add(inst)
    several = len(sessions) > 1
    inst_all = np.concatenate(inst_idx) if inst_idx else np.zeros(0, dtype=np.intp)
    sess_all = np.concatenate([np.full(s.n, m + 1) for m, s in enumerate(sessions)])
    names: list[str] = []
    parts: list[tuple[str, str | None, int | None]] = []
    copy: list[np.ndarray] = []
    for base in model.params:
        is_ins = base in ins
        per = several and ((is_ins and base not in shared) or (not is_ins and base in per_session))
        cp = np.full(inst_all.size, -1, dtype=int)
        for m in range(len(sessions)) if per else [None]:
            for inst in [None] if is_ins else instruments:
                if inst is not None and base in only and inst not in only[base]:
                    continue
                sel = np.ones(inst_all.size, dtype=bool)
                if m is not None:
                    sel &= sess_all == m + 1
                if inst is not None:
                    sel &= inst_all == instruments.index(inst)
                if not sel.any():
                    continue
                cp[sel] = len(names)
                parts.append((base, inst, None if m is None else m + 1))
                names.append(make_label(base, inst, None if m is None else m + 1))
        copy.append(cp)
    offsets = np.cumsum([0] + [s.n for s in sessions]).tolist()
    group = (sess_all - 1) * max(1, len(instruments)) + inst_all
    return Plan(model, names, parts, copy, instruments, len(sessions), offsets, group)


def combined_data(
    sessions: Sequence[Session],
    sigma_rad: float | None = None,
    *,
    model: Model | None = None,
    fixed: dict[str, float] | None = None,
) -> SightingData:
    """The sightings of all sessions, one after another, as one :class:`SightingData`
    (times and rows stay those of each session; ``model``, ``fixed``: which need the
    attitude rates, as :meth:`SightingData.from_session`)."""
    parts = [SightingData.from_session(s, sigma_rad, model=model, fixed=fixed) for s in sessions]
    if len(parts) == 1:
        return parts[0]

    def joined(f: str) -> np.ndarray | None:  # (the rates are None where no model needs them)
        arrays = [getattr(p, f) for p in parts]
        return None if any(a is None for a in arrays) else np.concatenate(arrays)

    return SightingData(**{f: joined(f) for f in parts[0].__dataclass_fields__})


def plan_instruments(plan: Plan, a: int, b: int) -> set[str]:
    """The instruments of sightings a:b (from the theodolite terms' copies)."""
    out: set[str] = set()
    for j, cp in enumerate(plan.copy):
        labels = [q for q in plan.labels_of(j) if plan.parts[q][1] is not None]
        if not labels or b <= a:
            continue
        if cp.strides == (0,):
            seen = {int(cp[a])}
        else:  # which labels the rows see: one counting pass, not a sort
            seen = set(np.flatnonzero(np.bincount(cp[a:b] + 1, minlength=plan.k + 1)) - 1)
        out.update(plan.parts[q][1] for q in labels if q in seen)
    return out
