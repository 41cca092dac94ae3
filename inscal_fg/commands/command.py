"""What the commands that read a session share: reading the session input (a CSV or a TPOINT
INDAT file, ``-`` for standard input), refusing output paths that would overwrite an input or
each other, and the ``--strict`` exit code. Used by :mod:`inscal_fg.compare` and
:mod:`inscal_fg.joint_cli` (docs/compare.md); below both in the import graph
(docs/architecture.md).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ..inputs import session as session_module
from ..inputs.session import Session
from ..inputs.stdio import STDIN_NAME, is_stdin
from ..inputs.tpoint import looks_like_indat, read_indat
from ..model.frames import INS_PARAMS, TILT_PARAMS
from ..plumbing.errors import InputError, located
from ..plumbing.outputs import check_paths, same_file, to_stdout
from ..reporting.report import IMAGE_SUFFIXES

STRICT_EXIT = 4
"""Exit code of ``--strict`` when a check of the delivered estimate failed."""


def strict_exit(
    checks: dict[str, Any],
    args: argparse.Namespace,
    mine_text: str | None = None,
    refs_text: str | None = None,
) -> int:
    """The exit status the checks give (the JSON's ``checks``): warnings on stderr, and
    :data:`STRICT_EXIT` with ``--strict`` when a check of the delivered estimate failed, with
    ``--strict-references`` also when a reference's (the paper KF's, the EKF's) failed.
    ``mine_text``/``refs_text``: what the warnings name (default: the failed checks' names;
    a joint run names where each failed)."""
    mine = checks.get("failed_delivered", checks["failed"])
    refs = [n for n in checks.get("failed_references", []) if n not in mine]
    strict_refs = bool(getattr(args, "strict_references", False))
    if mine:
        print(f"warning: model checks failed: {mine_text or ', '.join(mine)}", file=sys.stderr)
    if refs:
        print(
            f"warning: reference checks failed: {refs_text or ', '.join(refs)} (a reference "
            "beside the delivered estimate; "
            + (
                "--strict-references counts it)"
                if strict_refs
                else "it decides no exit status unless --strict-references is given)"
            ),
            file=sys.stderr,
        )
    if (args.strict or strict_refs) and mine:
        return STRICT_EXIT
    if strict_refs and refs:
        return STRICT_EXIT
    return 0


def read_input(
    path: str,
    fmt: str,
    azimuth_zero: str,
    sort: bool,
    progress: Callable | None = None,
    digest: bool = False,
) -> Session:
    """Read a session CSV or a TPOINT INDAT file (``fmt`` auto: TPOINT when it looks like one);
    ``<stdin>``: standard input's bytes, as read by :func:`inscal_fg.stdio.take`.
    ``digest``: the session carries the SHA-256 of the bytes read (``--save-calibration``)."""
    if is_stdin(path):
        pass
    elif not os.path.exists(path):
        raise InputError(located(path, None, None, "no such file", "check the path"))
    if os.path.isdir(path):
        raise InputError(located(path, None, None, "is a folder", "give a session file"))
    if fmt == "auto":
        fmt = "tpoint" if looks_like_indat(path) else "csv"
    if fmt == "tpoint":
        return read_indat(path, azimuth_zero=azimuth_zero)
    if azimuth_zero != "north":
        raise InputError(
            located(
                path,
                None,
                None,
                "--azimuth-zero south applies to TPOINT files only",
                "session CSV azimuths are from North; drop the option or add --format tpoint",
            )
        )
    # through the module: a test's monkeypatch of session.read_session is what runs
    return session_module.read_session(path, sort=sort, progress=progress, digest=digest)


FIGURE_OPTIONS = ("--plot",)
"""Outputs that are images: ``-`` (standard output) is refused for them."""


def check_outputs(outputs: dict[str, str | None], inputs: list[str]) -> None:
    """Refuse an output that is an input (or inside no writable place) or is given twice, an
    empty output path, and more than one output going to standard output (``-``)."""
    check_paths(outputs, no_stdout=FIGURE_OPTIONS)
    given = {opt: p for opt, p in outputs.items() if p and not to_stdout(p)}
    for opt, p in given.items():
        for inp in inputs:
            if inp != STDIN_NAME and same_file(p, inp):
                raise InputError(
                    located(
                        p,
                        None,
                        None,
                        f"{opt} would overwrite the input {inp}",
                        "choose another output path",
                    )
                )
        if opt != "--plot" and os.path.isdir(p):
            raise InputError(located(p, None, None, f"{opt} is a folder", "give a file name"))
        parent = Path(p).parent
        if opt != "--plot" and not parent.is_dir():
            raise InputError(
                located(
                    p,
                    None,
                    None,
                    f"folder {parent} does not exist",
                    "create it or choose another path",
                )
            )
    plot = given.get("--plot")
    if plot and Path(plot).suffix.lower() not in IMAGE_SUFFIXES and Path(plot).is_file():
        raise InputError(
            located(
                plot,
                None,
                None,
                "--plot is an existing file without an image suffix",
                f"give OUT.png (or {', '.join(IMAGE_SUFFIXES)}) or a folder",
            )
        )
    items = list(given.items())
    for i, (o1, p1) in enumerate(items):
        for o2, p2 in items[i + 1 :]:
            if same_file(p1, p2):
                raise InputError(
                    located(
                        p1,
                        None,
                        None,
                        f"{o1} and {o2} are the same file",
                        "give each output its own path",
                    )
                )


# --------------------------------------------------------------------------------------------
# --select-terms and --cross-validate (docs/term_selection.md): the options' own checks and
# the work, shared by a single and a joint run
# --------------------------------------------------------------------------------------------
def selection_options(args: argparse.Namespace, rw_auto: bool, ins_auto: bool) -> None:
    """The options' checks before any file is read (one line, exit 2): the candidates parsed
    into ``args.selection_candidates`` (None without ``--select-terms``), ``--cv-folds``
    checked into ``args.cv_k``."""
    from ..estimation import selection

    select = getattr(args, "select_terms", None)
    cv = bool(getattr(args, "cross_validate", False))
    args.selection_candidates = None
    args.cv_k = selection.DEFAULT_K
    folds = getattr(args, "cv_folds", None)
    if folds is not None:
        if select is None and not cv:
            raise InputError(
                located(
                    None,
                    None,
                    "--cv-folds",
                    "given without --select-terms or --cross-validate",
                    "add one of them or drop it",
                )
            )
        if folds < 2:
            raise InputError(
                located(
                    None,
                    None,
                    "--cv-folds",
                    f"{folds}: needs at least 2 folds",
                    "e.g. --cv-folds 5",
                )
            )
        args.cv_k = int(folds)
    if select is None and not cv:
        return
    opt = "--select-terms" if select is not None else "--cross-validate"
    clash = [
        ("--random-walk", bool(args.random_walk) or rw_auto),
        ("--prior", bool(args.prior)),
        ("--prior-from", bool(args.prior_from)),
        ("--ins-model auto", ins_auto),
    ]
    for other, given in clash:
        if given:
            raise InputError(
                located(
                    None,
                    None,
                    opt,
                    f"with {other}: the cross-validated least squares "
                    "has no priors, random walks or model choice",
                    f"drop {other}",
                )
            )
    if select is not None:
        try:
            args.selection_candidates = selection.parse_candidates(select)
        except ValueError as err:
            raise InputError(
                located(
                    None,
                    None,
                    "--select-terms",
                    str(err),
                    "give term names or families, comma separated",
                )
            ) from None


def refuse_instruments(args: argparse.Namespace, sessions: list[Session]) -> None:
    """A run of two instruments (an ``instrument`` column) selects no term set in this
    version: one line, exit 2."""
    from ..estimation.labels import instrument_codes

    if args.selection_candidates is None and not getattr(args, "cross_validate", False):
        return
    given = [("--select-terms", args.selection_candidates is not None),
             ("--cross-validate", getattr(args, "cross_validate", False)),
             ("--cv-folds", getattr(args, "cv_folds", None) is not None)]  # fmt: skip
    opt = "/".join(o for o, g in given if g)
    for s in sessions:
        if instrument_codes(s) is not None:
            raise InputError(
                located(
                    s.path,
                    None,
                    opt,
                    "a session with an instrument column (several "
                    "instruments): not supported in this version",
                    "run each instrument's sightings on their own",
                )
            )


def kept_by_fit(est: Any, sessions: list[Session]) -> list[Any]:
    """The sightings a fit kept, per session (a single run's Estimate: its rejected rows; a
    joint estimate: its ``kept``)."""
    import numpy as np

    if getattr(est, "kept", None) is not None and len(sessions) >= 1 and hasattr(est, "plan"):
        bounds = np.cumsum([0] + [s.n for s in sessions])
        return [
            np.asarray(est.kept[a:b], dtype=bool)
            for a, b in zip(bounds[:-1], bounds[1:], strict=True)
        ]
    rejected = np.asarray(getattr(est, "rejected_rows", []) or [], dtype=int)
    return [~np.isin(s.row, rejected) for s in sessions]


def masked_session(
    session: Session, args: argparse.Namespace, random_walk: Any, rw_auto: bool
) -> tuple[Session, dict[str, Any]]:
    """The session after ``--mask``/``--unmask`` (:mod:`inscal_fg.inputs.masks`) and their
    record; ``--random-walk`` refused on a session whose times are observation indices."""
    from ..inputs.masks import apply_masks, parse_records

    if session.index_times and (random_walk or rw_auto):
        raise InputError(
            located(session.path, None, "--random-walk",
                    "the session's times are observation indices (a TPOINT file without "
                    "sidereal times): a random walk over them means nothing",
                    "drop --random-walk; the sky_structure check names terms to add instead")
        )  # fmt: skip
    mask = parse_records(getattr(args, "mask", None), "--mask")
    unmask = parse_records(getattr(args, "unmask", None), "--unmask")
    return apply_masks(session, mask, unmask)


def parse_consider(text: str | None) -> str | dict[str, float]:
    """``--consider``'s value: ``auto`` (None: the default), ``off``, or
    ``NAME=Q[,NAME=Q...]`` (stated intensities, arcsec/sqrt(s), of candidates: INS terms and
    tilts) -> ``"auto"``, ``"off"`` or ``{NAME: Q}`` (:func:`inscal_fg.consider.deliver`).
    InputError naming the option on anything else (one line, exit 2)."""
    try:
        return _consider_spec(text)
    except ValueError as err:
        raise InputError(
            located(None, None, "--consider", str(err),
                    "give auto, off or NAME=Q[,NAME=Q...] (e.g. eps_n=0.008)")
        ) from None  # fmt: skip


def check_consider(spec: Any, model: Any, sessions: list[Session]) -> None:
    """Stated walks (``--consider NAME=Q``) name estimated parameters (in a joint run every
    copy of the term walks, each session on its own) and at least one ship session with times
    (one line, exit 2, before the work); the single run is the one-session case."""
    if not isinstance(spec, dict):
        return
    for name in spec:
        if name not in model.params:
            raise InputError(
                located(None, None, "--consider", f"{name} is not an estimated parameter "
                        f"({' '.join(model.params)})", "add it to --params or drop it")
            )  # fmt: skip
    if all(s.mount == "fixed" or s.index_times for s in sessions):
        raise InputError(
            located(None, None, "--consider", "stated walks on fixed mounts or sessions whose "
                    "times are observation indices", "drop --consider (no drift in time)")
        )  # fmt: skip


CONSIDER_CANDIDATES: tuple[str, ...] = INS_PARAMS["euler"] + INS_PARAMS["level"] + TILT_PARAMS
"""The parameters whose walks the consider covariance counts (inscal_fg.consider.CANDIDATES,
read here without loading the checks)."""


def _consider_spec(text: str | None) -> str | dict[str, float]:
    if text is None or text.strip() == "auto":
        return "auto"
    if text.strip() == "off":
        return "off"
    out: dict[str, float] = {}
    for item in text.split(","):
        name, eq, value = item.strip().partition("=")
        name = name.strip()
        if not eq or not name:
            raise ValueError(f"{item.strip()!r} is not NAME=Q (or auto, off)")
        if name not in CONSIDER_CANDIDATES:
            raise ValueError(
                f"{name} is not an INS term or tilt ({' '.join(CONSIDER_CANDIDATES)}): only "
                "their walks are considered"
            )
        try:
            q = float(value)
        except ValueError:
            raise ValueError(
                f"{name}={value.strip()}: Q is not a number (arcsec/sqrt(s))"
            ) from None
        if not (math.isfinite(q) and q >= 0.0):
            raise ValueError(f"{name}={value.strip()}: Q must be finite and >= 0")
        if name in out:
            raise ValueError(f"{name} given twice")
        out[name] = q
    return out
