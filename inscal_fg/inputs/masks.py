"""Star masks: ``--mask N,M,...`` and ``--unmask N,...`` by record number (issue 24).

A **record** is what TPOINT numbers: the Nth observation line of an INDAT file (1-based),
the lines the file itself masks (starting with ``;``) counted too, so that a record keeps its
number whether it is masked in the file or on the command line. For a session CSV it is the
data row (the first line under the header is record 1; the file row, as errors name it, is
the record + 1). ``--mask`` leaves records out of the fit, ``--unmask`` brings the file's
``;`` records back in (a record both masked and unmasked is an error). Applied once, right
after the session is read and before anything is fitted; what was applied is recorded
(:func:`mask_record`: the JSON's ``masks``, the calibration file, the ``.mod`` caption).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..plumbing.errors import InputError, located
from .session import Session


def parse_records(text: str | None, option: str) -> list[int]:
    """``"3,17, 18"`` -> ``[3, 17, 18]`` (sorted, unique); one-line error on anything else."""
    if text is None:
        return []
    out = set()
    for item in text.replace(" ", ",").split(","):
        if not item:
            continue
        if not (item.isascii() and item.isdigit()) or int(item) < 1:
            raise InputError(
                located(
                    None,
                    None,
                    option,
                    f"{item!r} is not a record number",
                    "give 1-based record numbers separated by commas, e.g. 3,17",
                )
            )
        out.add(int(item))
    if not out:
        raise InputError(located(None, None, option, "empty list", "give record numbers"))
    return sorted(out)


def record_numbers(session: Session) -> np.ndarray:
    """Each sighting's record number: an INDAT file's (``indat_record``), else the CSV's data
    row (file row - 1)."""
    if session.extra is not None and "indat_record" in session.extra:
        return np.asarray(session.extra["indat_record"], dtype=int)
    return np.asarray(session.row, dtype=int) - 1


def apply_masks(session: Session, mask: list[int], unmask: list[int]) -> tuple[Session, dict]:
    """The session without the ``mask`` records and with the file's masked ``unmask`` records,
    and the record of it (:func:`mask_record`). Unchanged (the same object) when neither is
    given. A record the file does not have, one given in both lists, or an ``--unmask`` of a
    record that is not masked: one-line error naming the session file."""
    where = session.path or "session"
    if not mask and not unmask:
        return session, mask_record(session, [], [])
    both = sorted(set(mask) & set(unmask))
    if both:
        raise InputError(
            located(
                None, None, "--mask/--unmask", f"record(s) {both} given in both", "give it once"
            )
        )
    full, file_masked = session.indat_records or (session, np.zeros(session.n, dtype=bool))
    rec = record_numbers(full)
    known = set(rec.tolist())
    for option, items in (("--mask", mask), ("--unmask", unmask)):
        bad = [r for r in items if r not in known]
        if bad:
            raise InputError(
                located(
                    where,
                    None,
                    option,
                    f"no record {bad[0]} (the file has records {int(rec.min())}-{int(rec.max())})",
                    "give record numbers of this file (1-based, as TPOINT counts)",
                )
            )
    not_masked = [r for r in unmask if not file_masked[np.flatnonzero(rec == r)[0]]]
    if not_masked:
        raise InputError(
            located(
                where,
                None,
                "--unmask",
                f"record {not_masked[0]} is not masked in the file",
                "--unmask brings back a ';' line; drop it",
            )
        )
    keep = (~file_masked | np.isin(rec, unmask)) & ~np.isin(rec, mask)
    if not keep.any():
        raise InputError(located(where, None, "--mask", "every record is masked", "keep some"))
    out = full.subset(keep)
    out.warnings = list(session.warnings)
    if unmask:
        out.warnings.append(f"{where}: record(s) {', '.join(map(str, unmask))} unmasked (--unmask)")
    out.indat_records = session.indat_records
    return out, mask_record(out, mask, unmask)


def mask_record(session: Session, mask: list[int], unmask: list[int]) -> dict[str, Any]:
    """The JSON's ``masks``: ``masked`` (``--mask``), ``unmasked`` (``--unmask``),
    ``file_masked`` (the file's own ``;`` records still left out) and ``records_used``."""
    file_masked: list[int] = []
    if session.indat_records is not None:  # (a CSV masks nothing itself: no pass over its rows)
        full, fm = session.indat_records
        used = set(record_numbers(session).tolist())
        rec = record_numbers(full)
        file_masked = [int(r) for r, m in zip(rec, fm, strict=True) if m and int(r) not in used]
    return {
        "masked": list(mask),
        "unmasked": list(unmask),
        "file_masked": file_masked,
        "records_used": int(session.n),
    }


def caption_note(masks: dict[str, Any] | None) -> str:
    """What a ``.mod`` caption says of the masks (empty when no record is left out)."""
    if not masks:
        return ""
    left = sorted(set(masks.get("masked", [])) | set(masks.get("file_masked", [])))
    return f" (masked: {','.join(map(str, left))})" if left else ""


def joint_header_count_warning(
    path: str, n_header: int, n_read: list[int], n_used: list[int]
) -> str | None:
    """A joint run's form of :func:`header_count_warning`: a ``.mod`` file is one night's fit,
    so it agrees when its header counts the records one of the sessions uses, or all of them;
    else the warning names every session's count (``n_read``, ``n_used``: per session)."""
    if n_header in n_used or n_header == sum(n_used):
        return None
    text = header_count_warning(path, n_header, sum(n_read), sum(n_used))
    if text is None:  # (not reached: the sum differs)
        return None
    each = ", ".join(f"session {m + 1} {u}" for m, u in enumerate(n_used))
    return text.replace(" records", f" records ({each})", 1)


def header_count_warning(path: str, n_header: int, n_read: int, n_used: int) -> str | None:
    """The one-line warning when a ``--model`` file's header star count (its ``T`` line) is
    not the number of records this fit uses (``n_used``, of ``n_read`` read after the masks);
    None when they agree."""
    if n_header == n_used:
        return None
    diff = n_used - n_header
    why = f" ({n_read - n_used} rejected by the robust fit)" if n_read != n_used else ""
    return (
        f"{path}: its header counts {n_header} stars, this fit uses {n_used} records{why}: "
        f"{abs(diff)} {'more' if diff > 0 else 'fewer'}; TPOINT may have masked stars this fit "
        "keeps (--mask N,... them), or the file is of another run"
    )
