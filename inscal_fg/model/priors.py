"""Priors on the parameters: one parser and one check for every estimator.

A prior is ``{NAME: (value_arcsec, sigma_arcsec)}`` (a dockside theodolite calibration, an INS
specification). :func:`parse_prior` reads the command line's ``NAME=VALUE+-SIGMA``;
:func:`check_priors` validates a prior dict against the estimated parameters and converts it
to radians. The factor graph, the drift smoother and the EKF (:mod:`inscal_fg.kalman_ref`) all
call it, so a prior is accepted or refused, with the same message, by every method.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

from ..plumbing.errors import InputError
from . import frames
from .frames import ARCSEC, Model
from .limits import check_prior


def parse_prior(text: str) -> tuple[str, float, float]:
    """``"NAME=VALUE+-SIGMA"`` (arcsec) -> (name, value_arcsec, sigma_arcsec).

    ``±`` is accepted for ``+-``. Raises InputError naming what is wrong.
    """
    s = text.strip().replace("±", "+-")
    usage = "write it as NAME=VALUE+-SIGMA in arcsec, e.g. tilt_bow=12.5+-2"
    if "=" not in s or "+-" not in s:
        raise InputError(f"--prior {text!r}: not of the form NAME=VALUE+-SIGMA; {usage}")
    name, rest = s.split("=", 1)
    name = name.strip()
    if not frames.is_param(name):
        raise InputError(
            f"--prior {text!r}: unknown parameter {name!r}; known: {' '.join(frames.ALL_PARAMS)} "
            "and TPOINT's terms (python -m inscal_fg.compare --list-terms)"
        )
    val_s, sig_s = rest.split("+-", 1)
    try:
        value, sigma = float(val_s), float(sig_s)
    except ValueError:
        raise InputError(f"--prior {text!r}: VALUE and SIGMA must be numbers; {usage}") from None
    if not (math.isfinite(value) and math.isfinite(sigma)) or sigma <= 0.0:
        raise InputError(f"--prior {text!r}: SIGMA must be a positive finite number; {usage}")
    value, sigma = check_prior(name, value, sigma, "--prior")  # physically meaningful ranges
    return name, value, sigma


def check_priors(
    model: Model, priors: Mapping[str, tuple[float, float]] | None
) -> dict[str, tuple[float, float]]:
    """Validate ``{NAME: (value_arcsec, sigma_arcsec)}`` against the estimated parameters of
    ``model``; returns them in radians. InputError for a prior on a parameter that is not
    estimated, or a value/sigma that is not finite or a sigma that is not positive."""
    out: dict[str, tuple[float, float]] = {}
    for name, (value, sigma) in (priors or {}).items():
        if name not in model.params:
            raise InputError(
                f"prior on {name!r}, which is not estimated (parameters: "
                f"{' '.join(model.params)}); add it to --params or drop the prior"
            )
        if not (math.isfinite(value) and math.isfinite(sigma) and sigma > 0):
            raise InputError(
                f"prior on {name!r}: value and sigma must be finite numbers and sigma > 0 "
                f"(got {value:g} +- {sigma:g} arcsec)"
            )
        check_prior(name, value, sigma, "prior")
        out[name] = (float(value) * ARCSEC, float(sigma) * ARCSEC)
    return out
