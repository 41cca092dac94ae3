"""Simulated calibration sessions with known truth.

A session is what a measurement ship logs while its deck theodolite tracks stars: the theodolite
reading, the INS-reported attitude, the time, and either the star (with the GPS position and the
weather) or, for the paper's idealized setup, the reference direction itself. The simulator makes
such a session from a :class:`Scenario` and a seed, and a *truth* dictionary beside it (written to
``NAME.truth.json``; truth never goes into the session file).

How a sighting is made (all angles radians inside, degrees/arcsec only at the file edge):

1. the true ship attitude: heading profile (constant, a turn, or a set of headings, one per
   group of passes) plus yaw sway; roll and pitch as sums of sinusoids;
2. the true star direction in the local level frame (NED): a fixed direction (the paper's
   A = 0, E = 40 deg) or a catalogue star through :func:`inscal_fg.astrometry.star_azel` at the
   logged UTC, GPS position and weather -- the same function and the same inputs the session
   reader uses, so the reader reproduces the reference exactly;
3. the INS-reported attitude: ``euler`` model ``angle_reported = angle_true + offset``;
   ``level`` model ``R_LB_reported = Exp(eps) R_LB_true``;
4. the reading: :func:`inscal_fg.frames.predict_reading` of the true direction, the *reported*
   attitude and the true parameters (it maps the reported attitude back to the true one, so
   step 3 and this step are consistent by construction), then white noise of ``sigma_arcsec`` on
   the sky (the azimuth angle gets ``sigma / cos(E)``), outliers and dropouts.

Time-varying truth (random-walk drift, Schuler oscillation) is defined on knots every
``drift_knot_s`` seconds and linearly interpolated to the sightings; the truth file stores the
knots, so :func:`truth_values` reproduces every sighting's true parameters exactly.

Command line::

    python -m inscal_fg.simulate --scenario cruise --out S.csv --seed 1 [--n 5000] [--force]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from ..inputs import astrometry, catalog
from ..model import frames
from ..model.frames import ARCSEC
from ..model.limits import UTC_YEARS, check_rows
from ..plumbing.errors import InputError, located, name_values
from ..plumbing.guard import run
from ..plumbing.outputs import atomic_write_text, check_paths, to_stdout
from .process import parse_process
from .process import sample as process_sample

SCHULER_PERIOD_S = 84.4 * 60.0
"""Schuler period of an INS level loop (84.4 min), sqrt(R_earth / g)."""

EARTH_RADIUS_M = 6_371_000.0
"""Mean Earth radius, used only to dead-reckon the ship's GPS track."""

KNOT_M_S = 1852.0 / 3600.0
"""One knot in m/s."""

TRUTH_FORMAT = "inscal_fg.simulate truth v1"

_DEG = np.pi / 180.0
_CHUNK = 50_000
MAX_LATENCY_MS = 1000.0
"""Largest |latency| the simulator makes (ms)."""
_RATE_STEP_S = 1e-4
"""Step of the central difference that gives the written rate columns (error ~1e-9 deg/s)."""


@dataclass(frozen=True)
class Scenario:
    """Every setting of a simulated session. Angles in the unit their name says.

    Timeline: sightings come in passes of ``pass_duration_s`` at ``rate_hz``, separated by
    ``slew_s`` without sightings; ``n`` sightings in all (before dropouts), so the session lasts
    about ``ceil(n / (pass_duration_s rate_hz)) (pass_duration_s + slew_s)`` seconds.
    """

    name: str = "custom"
    description: str = ""
    # --- timeline
    n: int = 2000
    rate_hz: float = 10.0
    pass_duration_s: float = 30.0
    slew_s: float = 30.0
    # --- sky: "fixed" directions (one per pass, cycling) or catalogue "stars"
    sky: str = "fixed"
    ref_az_deg: tuple[float, ...] = (0.0,)
    ref_el_deg: tuple[float, ...] = (40.0,)
    stars: tuple[str, ...] = ()
    """Star names/HIP numbers to cycle through; empty: pick visible catalogue stars at random."""
    min_el_deg: float = 20.0
    max_el_deg: float = 75.0
    write_ref: bool = False
    """Star sessions: also write ``ref_az_deg ref_el_deg`` (fixed sessions always do)."""
    utc_start: str = "2026-03-20T19:30:00"
    lat_deg: float = 20.0
    lon_deg: float = 120.0
    height_m: float = 15.0
    pressure_hpa: float | None = 1013.25
    temp_c: float | None = 15.0
    rel_humidity: float | None = 0.7
    wavelength_um: float | None = 0.55
    speed_kn: float = 12.0
    # --- ship attitude
    heading_profile: str = "constant"
    """``constant`` (heading_deg[0]), ``turn`` (heading_deg[0] + turn_rate_deg_s t) or ``steps``
    (the passes split into len(heading_deg) consecutive groups, one heading each)."""
    heading_deg: tuple[float, ...] = (0.0,)
    turn_rate_deg_s: float = 0.0
    roll_amp_deg: tuple[float, ...] = (5.0,)
    roll_period_s: tuple[float, ...] = (9.0,)
    roll_phase_deg: tuple[float, ...] = (0.0,)
    pitch_amp_deg: tuple[float, ...] = (2.0,)
    pitch_period_s: tuple[float, ...] = (6.5,)
    pitch_phase_deg: tuple[float, ...] = (30.0,)
    yaw_amp_deg: float = 0.0
    yaw_period_s: float = 12.0
    # --- errors (truth)
    ins_model: str = "euler"
    params_arcsec: dict[str, float] = field(default_factory=dict)
    """Constant parameter values (arcsec); missing ones are zero."""
    drift_arcsec_per_sqrt_s: dict[str, float] = field(default_factory=dict)
    """Random-walk intensity q of time-varying parameters: var grows by q^2 per second."""
    schuler_amp_arcsec: float = 0.0
    """Amplitude of an 84.4-min oscillation of the INS level errors (the two axes in quadrature,
    random phase)."""
    drift_knot_s: float = 1.0
    process: tuple[str, ...] = ()
    """Gauss-Markov processes of terms (zero-mean, added to their constants), in compare's
    ``--process`` syntax, e.g. ``tilt_bow=gm2:zeta=0.1,period_s=8,sigma_arcsec=5``; drawn on
    the ``drift_knot_s`` grid exactly (:func:`inscal_fg.process.sample`)."""
    sigma_arcsec: float = 1.0
    outlier_fraction: float = 0.0
    """Fraction of single sightings made on another star than the logged one."""
    outlier_pass_fraction: float = 0.0
    """Fraction of whole passes that tracked another star (one offset for the whole pass)."""
    outlier_min_deg: float = 0.1
    outlier_max_deg: float = 1.0
    dropout_fraction: float = 0.0
    min_deck_el_deg: float = 3.0
    max_deck_el_deg: float = 87.0
    """Sightings outside this theodolite (deck) elevation range cannot be made and are dropped."""
    write_sigma: bool = False
    """Write ``sigma_az_arcsec sigma_el_arcsec`` columns (the nominal noise) into the session."""
    write_rates: bool = False
    """Write the INS rate columns ``ins_*_rate_dps`` (the exact rates of the logged attitude)."""

    def validated(self) -> Scenario:
        """Check the settings; raise :class:`InputError` with what to fix."""

        def bad(what: str, fix: str) -> InputError:
            return InputError(f"scenario {self.name!r}: {what}; {fix}")

        if self.n < 1:
            raise bad(f"n = {self.n}", "give at least one sighting")
        _check_ranges(self, bad)
        if not self.rate_hz > 0 or not self.pass_duration_s > 0 or self.slew_s < 0:
            raise bad("rate_hz and pass_duration_s must be > 0, slew_s >= 0", "fix the timeline")
        if self.sky not in ("fixed", "stars"):
            raise bad(f"sky = {self.sky!r}", "use 'fixed' or 'stars'")
        if self.sky == "fixed" and (
            len(self.ref_az_deg) == 0 or len(self.ref_az_deg) != len(self.ref_el_deg)
        ):
            raise bad("ref_az_deg and ref_el_deg differ in length", "give one az per el")
        if self.heading_profile not in ("constant", "turn", "steps"):
            raise bad(f"heading_profile = {self.heading_profile!r}", "use constant, turn or steps")
        if len(self.heading_deg) == 0:
            raise bad("heading_deg is empty", "give at least one heading")
        for axis in ("roll", "pitch"):
            k = {len(getattr(self, f"{axis}_{p}")) for p in ("amp_deg", "period_s", "phase_deg")}
            if len(k) != 1:
                raise bad(f"{axis} amplitude/period/phase lists differ in length", "match them")
            if any(p <= 0 for p in getattr(self, f"{axis}_period_s")):
                raise bad(f"{axis}_period_s must be > 0", "fix the periods")
        if self.ins_model not in frames.INS_PARAMS:
            raise bad(f"ins_model = {self.ins_model!r}", "use 'euler' or 'level'")
        allowed = frames.INS_PARAMS[self.ins_model] + frames.THEODOLITE_PARAMS
        for what, d in (("params", self.params_arcsec), ("drift", self.drift_arcsec_per_sqrt_s)):
            for name in d:
                if name not in allowed and not frames.is_param(name, self.ins_model):
                    raise bad(
                        f"unknown {what} name {name!r} for ins_model {self.ins_model!r}",
                        f"use one of {' '.join(allowed)} or a term of the term table "
                        "(docs/terms.md)",
                    )
        if abs(self.params_arcsec.get(frames.LATENCY, 0.0)) > MAX_LATENCY_MS:
            raise bad(
                f"latency {self.params_arcsec[frames.LATENCY]:g} ms",
                f"give a delay within +-{MAX_LATENCY_MS:g} ms",
            )
        if frames.LATENCY in self.drift_arcsec_per_sqrt_s:
            raise bad("a random walk of latency", "the delay is a constant (--param latency=MS)")
        for name in parse_process(self.process):
            if name == frames.LATENCY or (
                name not in allowed and not frames.is_param(name, self.ins_model)
            ):
                raise bad(f"a process of {name!r}", f"give a process of one of {' '.join(allowed)}")
        fractions = (self.outlier_fraction, self.outlier_pass_fraction, self.dropout_fraction)
        if not all(0 <= f < 1 for f in fractions):
            raise bad(
                "outlier_fraction, outlier_pass_fraction and dropout_fraction must be in [0, 1)",
                "fix them",
            )
        if self.sigma_arcsec < 0 or self.drift_knot_s <= 0:
            raise bad("sigma_arcsec must be >= 0 and drift_knot_s > 0", "fix them")
        if self.stars and self.sky != "stars":
            raise bad("a star list is given but sky is 'fixed'", "add --set sky=stars")
        if not self.min_el_deg < self.max_el_deg:
            raise bad("min_el_deg must be below max_el_deg", "fix the elevation window")
        if not self.min_deck_el_deg < self.max_deck_el_deg:
            raise bad("min_deck_el_deg must be below max_deck_el_deg", "fix the deck window")
        if not self.outlier_min_deg <= self.outlier_max_deg:
            raise bad("outlier_min_deg must not exceed outlier_max_deg", "fix the outlier range")
        return self


_RANGES: dict[str, tuple[float, float, str]] = {
    # setting: (lo, hi, what to give); docs/conventions.md "Ranges and bounds"
    "rate_hz": (1e-6, 1000.0, "sightings per second, at most 1000"),
    "pass_duration_s": (1e-3, 86400.0, "a pass duration of at most a day"),
    "slew_s": (0.0, 86400.0, "a time between passes of at most a day"),
    "ref_az_deg": (-720.0, 720.0, "azimuths in degrees"),
    "ref_el_deg": (-90.0, 90.0, "elevations in [-90, 90] degrees"),
    "min_el_deg": (-90.0, 90.0, "an elevation in degrees"),
    "max_el_deg": (-90.0, 90.0, "an elevation in degrees"),
    "lat_deg": (-90.0, 90.0, "a latitude in degrees"),
    "lon_deg": (-720.0, 720.0, "a longitude in degrees"),
    "height_m": (-1000.0, 20000.0, "a height above the ellipsoid in metres"),
    "pressure_hpa": (0.0, 1200.0, "a pressure in hPa"),
    "temp_c": (-90.0, 60.0, "an air temperature in degrees Celsius"),
    "rel_humidity": (0.0, 1.0, "a relative humidity 0-1"),
    "wavelength_um": (1e-3, 1e6, "a wavelength in micrometres"),
    "speed_kn": (0.0, 100.0, "a ship speed in knots"),
    "heading_deg": (-720.0, 720.0, "headings in degrees"),
    "turn_rate_deg_s": (-30.0, 30.0, "a turn rate in deg/s"),
    "roll_amp_deg": (-60.0, 60.0, "roll amplitudes in degrees"),
    "roll_period_s": (1e-3, 1e6, "periods in seconds"),
    "roll_phase_deg": (-720.0, 720.0, "phases in degrees"),
    "pitch_amp_deg": (-60.0, 60.0, "pitch amplitudes in degrees"),
    "pitch_period_s": (1e-3, 1e6, "periods in seconds"),
    "pitch_phase_deg": (-720.0, 720.0, "phases in degrees"),
    "yaw_amp_deg": (-60.0, 60.0, "a yaw amplitude in degrees"),
    "yaw_period_s": (1e-3, 1e6, "a period in seconds"),
    "params_arcsec": (-3.6e4, 3.6e4, "parameter values in arcsec (|value| <= 10 deg)"),
    "drift_arcsec_per_sqrt_s": (0.0, 100.0, "random-walk intensities in arcsec/sqrt(s)"),
    "schuler_amp_arcsec": (0.0, 3.6e4, "an amplitude in arcsec"),
    "drift_knot_s": (1e-3, 1e8, "a knot spacing in seconds"),
    "sigma_arcsec": (0.0, 3.6e4, "a noise in arcsec (0: noise-free)"),
    "outlier_min_deg": (0.0, 180.0, "an offset in degrees"),
    "outlier_max_deg": (0.0, 180.0, "an offset in degrees"),
    "min_deck_el_deg": (-90.0, 90.0, "a deck elevation in degrees"),
    "max_deck_el_deg": (-90.0, 90.0, "a deck elevation in degrees"),
}


def _check_ranges(sc: Scenario, bad) -> None:
    """Every number of a scenario finite and within :data:`_RANGES`; the time readable."""

    check_rows(sc.n, f"scenario {sc.name!r}: n")
    for name, (lo, hi, what) in _RANGES.items():
        value = getattr(sc, name)
        if value is None:
            continue
        items = value.values() if isinstance(value, dict) else np.atleast_1d(value)
        for v in items:
            try:
                v = float(v)
            except (TypeError, ValueError):
                raise bad(f"{name} = {v!r} is not a number", f"give {what}") from None
            if not (np.isfinite(v) and lo <= v <= hi):
                raise bad(f"{name} = {v:g} is outside [{lo:g}, {hi:g}]", f"give {what}")
    try:
        t = pd.Timestamp(sc.utc_start)
    except (ValueError, TypeError, OverflowError):
        raise bad(
            f"utc_start = {sc.utc_start!r} is not an ISO 8601 time", "e.g. 2026-03-20T19:30:00"
        ) from None
    if pd.isna(t) or not UTC_YEARS[0] <= t.year <= UTC_YEARS[1] - 1:
        raise bad(f"utc_start = {sc.utc_start!r}", f"give a year in {UTC_YEARS[0]}-{UTC_YEARS[1]}")


# --------------------------------------------------------------------------------------------
# Presets
# --------------------------------------------------------------------------------------------
_CRUISE_PARAMS = {
    "droll": 40.0,
    "dpitch": -25.0,
    "dheading": 60.0,
    "tilt_bow": 20.0,
    "tilt_stbd": -15.0,
    "c": 8.0,
    "b": -5.0,
    "g": 30.0,
    "h": -12.0,
}
_CRUISE: dict[str, Any] = dict(
    n=3000,
    rate_hz=10.0,
    pass_duration_s=20.0,
    slew_s=100.0,
    sky="stars",
    heading_profile="steps",
    heading_deg=(30.0, 120.0, 210.0, 300.0),
    roll_amp_deg=(5.0, 1.5),
    roll_period_s=(9.0, 14.0),
    roll_phase_deg=(0.0, 40.0),
    pitch_amp_deg=(2.0, 0.7),
    pitch_period_s=(6.5, 11.0),
    pitch_phase_deg=(30.0, 100.0),
    yaw_amp_deg=1.0,
    yaw_period_s=12.0,
    speed_kn=15.0,
    ins_model="euler",
    params_arcsec=_CRUISE_PARAMS,
    drift_arcsec_per_sqrt_s={"droll": 0.01, "dpitch": 0.01, "dheading": 0.01},
    drift_knot_s=5.0,
    sigma_arcsec=3.0,
)

_ROLLING_SHIP: dict[str, Any] = dict(
    rate_hz=10.0,
    pass_duration_s=20.0,
    slew_s=10.0,
    sky="fixed",
    ref_az_deg=(10.0, 100.0, 190.0, 280.0, 55.0, 145.0, 235.0, 325.0),
    ref_el_deg=(25.0, 40.0, 55.0, 70.0, 30.0, 45.0, 60.0, 35.0),
    heading_profile="steps",
    heading_deg=(0.0, 90.0, 180.0, 270.0),
    roll_amp_deg=(6.0,),
    roll_period_s=(8.0,),
    roll_phase_deg=(0.0,),
    pitch_amp_deg=(2.0,),
    pitch_period_s=(6.0,),
    pitch_phase_deg=(30.0,),
    yaw_amp_deg=1.0,
    yaw_period_s=12.0,
    speed_kn=0.0,
    ins_model="euler",
)
"""The rolling ship of the ``latency`` and ``flexure`` presets: 10 Hz, 8 fixed directions, four
headings, passes of 20 s, roll 6 deg in 8 s (up to 4.7 deg/s), pitch 2 deg in 6 s, yaw 1 deg."""

PRESETS: dict[str, dict[str, Any]] = {
    "paper": dict(
        description=(
            "The paper's Table 3: reference A = 0, E = 40 deg; roll 8 sin(w1 t), pitch "
            "20 sin(w2 t) deg (periods 10 s and 6 s); droll = 50, dpitch = 100 arcsec; four runs "
            "of 750 sightings (pass_id 1-4) on headings 0, 90, 180, 270 deg; 10 arcsec noise."
        ),
        n=3000,
        rate_hz=10.0,
        pass_duration_s=75.0,
        slew_s=60.0,
        sky="fixed",
        ref_az_deg=(0.0,),
        ref_el_deg=(40.0,),
        heading_profile="steps",
        heading_deg=(0.0, 90.0, 180.0, 270.0),
        roll_amp_deg=(8.0,),
        roll_period_s=(10.0,),
        roll_phase_deg=(0.0,),
        pitch_amp_deg=(20.0,),
        pitch_period_s=(6.0,),
        pitch_phase_deg=(0.0,),
        speed_kn=0.0,
        ins_model="euler",
        params_arcsec={"droll": 50.0, "dpitch": 100.0},
        sigma_arcsec=10.0,
    ),
    "paper-heading": dict(
        description=(
            "The paper's Table 4: heading calibration after the level is corrected: the Table 3 "
            "geometry on heading 0, one run of 2000 sightings, dheading = 2 arcsec, "
            "droll = dpitch = 0, 10 arcsec noise."
        ),
        n=2000,
        rate_hz=10.0,
        pass_duration_s=200.0,
        slew_s=0.0,
        sky="fixed",
        ref_az_deg=(0.0,),
        ref_el_deg=(40.0,),
        heading_profile="constant",
        heading_deg=(0.0,),
        roll_amp_deg=(8.0,),
        roll_period_s=(10.0,),
        roll_phase_deg=(0.0,),
        pitch_amp_deg=(20.0,),
        pitch_period_s=(6.0,),
        pitch_phase_deg=(0.0,),
        speed_kn=0.0,
        ins_model="euler",
        params_arcsec={"dheading": 2.0},
        sigma_arcsec=10.0,
    ),
    "cruise": dict(
        _CRUISE,
        description=(
            "A calibration cruise: 15 passes of 20 s at 10 Hz on random catalogue stars "
            "(20-75 deg elevation), four headings, 15 kn, roll 5 deg, theodolite errors, slow "
            "random-walk INS drift (0.01 arcsec/sqrt(s)), 3 arcsec noise; euler INS model."
        ),
    ),
    "outliers": dict(
        _CRUISE,
        description="cruise with 5% misidentified stars (0.1-1 deg off).",
        outlier_fraction=0.05,
    ),
    "degenerate": dict(
        _CRUISE,
        description=(
            "cruise on one constant heading in a calm sea (no roll, pitch or yaw), level INS "
            "model: the INS level errors eps_n, eps_e and the theodolite tilt cannot be "
            "separated, nor eps_d from g."
        ),
        heading_profile="constant",
        heading_deg=(45.0,),
        yaw_amp_deg=0.0,
        roll_amp_deg=(),
        roll_period_s=(),
        roll_phase_deg=(),
        pitch_amp_deg=(),
        pitch_period_s=(),
        pitch_phase_deg=(),
        ins_model="level",
        params_arcsec={
            "eps_n": 30.0,
            "eps_e": -20.0,
            "eps_d": 40.0,
            "tilt_bow": 20.0,
            "tilt_stbd": -15.0,
            "c": 8.0,
            "b": -5.0,
            "g": 30.0,
            "h": -12.0,
        },
        drift_arcsec_per_sqrt_s={},
    ),
    "drift": dict(
        _CRUISE,
        description=(
            "One hour of passes (40 passes of 20 s at 5 Hz, one every 90 s) with random-walk "
            "INS errors (0.1 arcsec/sqrt(s)) and a 5 arcsec Schuler oscillation of the level "
            "errors."
        ),
        n=4000,
        rate_hz=5.0,
        pass_duration_s=20.0,
        slew_s=70.0,
        drift_arcsec_per_sqrt_s={"droll": 0.1, "dpitch": 0.1, "dheading": 0.1},
        schuler_amp_arcsec=5.0,
        drift_knot_s=1.0,
    ),
    "latency": dict(
        description=(
            "A rolling ship at 10 Hz whose INS output is 5 ms late (--param latency=MS): roll "
            "6 deg in 8 s (up to 4.7 deg/s), pitch 2 deg in 6 s, yaw 1 deg; 8 fixed directions, "
            "four headings, passes of 20 s; the theodolite errors of cruise; 3 arcsec noise."
        ),
        n=2000,
        **_ROLLING_SHIP,
        params_arcsec={**_CRUISE_PARAMS, "latency": 5.0},
        sigma_arcsec=3.0,
    ),
    "flexure": dict(
        description=(
            "Dynamic deck flexure on a rolling ship: the theodolite's mounting tilts are their "
            "constants plus second-order Gauss-Markov processes (zeta 0.3, period 8 s, 4 arcsec; "
            "--process NAME=gm2:... to change), 1500 sightings at 10 Hz on 8 fixed directions, "
            "four headings, roll 6 deg in 8 s; the theodolite errors of cruise with the INS "
            "level aligned (droll = dpitch = 0: a roll offset is a starboard tilt, and a pitch "
            "offset nearly a bow tilt, on this geometry); 2 arcsec noise."
        ),
        n=1500,
        **_ROLLING_SHIP,
        params_arcsec={**_CRUISE_PARAMS, "droll": 0.0, "dpitch": 0.0},
        process=(
            "tilt_bow=gm2:zeta=0.3,period_s=8,sigma_arcsec=4",
            "tilt_stbd=gm2:zeta=0.3,period_s=8,sigma_arcsec=4",
        ),
        drift_knot_s=0.1,
        sigma_arcsec=2.0,
    ),
}
"""Preset scenarios: overrides of the :class:`Scenario` defaults (see docs/simulator.md)."""


_INS_EQUIVALENT = {
    "droll": "eps_n",
    "dpitch": "eps_e",
    "dheading": "eps_d",
    "eps_n": "droll",
    "eps_e": "dpitch",
    "eps_d": "dheading",
}
"""The axes on which the two INS models agree to first order for a level ship on heading 0
(and exactly, at any attitude, for dheading = eps_d)."""


def preset(name: str, **overrides: Any) -> Scenario:
    """The preset scenario ``name`` (a key of :data:`PRESETS`) with optional overrides.

    Switching ``ins_model`` away from the preset's carries its INS values to the equivalent
    axes of the other model (droll -> eps_n, dpitch -> eps_e, dheading -> eps_d and back) unless
    ``params_arcsec`` / ``drift_arcsec_per_sqrt_s`` are given too.
    """
    if name not in PRESETS:
        raise InputError(f"unknown scenario {name!r}; use one of {', '.join(PRESETS)}")
    settings = dict(PRESETS[name])
    model = overrides.get("ins_model", settings.get("ins_model", "euler"))
    for key in ("params_arcsec", "drift_arcsec_per_sqrt_s"):
        # switching the INS model carries the preset's INS values over to the equivalent axes
        settings[key] = {
            _INS_EQUIVALENT.get(k, k) if k not in frames.INS_PARAMS.get(model, ()) else k: v
            for k, v in settings.get(key, {}).items()
        }
    settings.update(overrides)
    return Scenario(name=name, **settings).validated()


# --------------------------------------------------------------------------------------------
# Simulation
# --------------------------------------------------------------------------------------------
def _sinusoids(t: np.ndarray, amp_deg, period_s, phase_deg) -> np.ndarray:
    """sum_i amp_i sin(2 pi t / period_i + phase_i), radians."""
    out = np.zeros_like(t)
    for a, p, ph in zip(amp_deg, period_s, phase_deg, strict=True):
        out += a * _DEG * np.sin(2.0 * np.pi * t / p + ph * _DEG)
    return out


def _timeline(sc: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """(t_us int64, pass index) of all n sightings; times on whole microseconds."""
    per_pass = max(1, int(round(sc.pass_duration_s * sc.rate_hz)))
    j = np.arange(sc.n)
    k = j // per_pass
    i = j % per_pass
    t = k * (sc.pass_duration_s + sc.slew_s) + i / sc.rate_hz
    return np.round(t * 1e6).astype(np.int64), k


def _heading_base(sc: Scenario, t: np.ndarray, k: np.ndarray, n_pass: int) -> np.ndarray:
    """Course over ground (rad) before yaw sway."""
    h = np.asarray(sc.heading_deg, dtype=float) * _DEG
    if sc.heading_profile == "constant":
        return np.full_like(t, h[0])
    if sc.heading_profile == "turn":
        return h[0] + sc.turn_rate_deg_s * _DEG * t
    group = (k * len(h)) // max(n_pass, 1)  # steps: consecutive groups of passes
    return h[np.minimum(group, len(h) - 1)]


def _ship_track(sc: Scenario, t: np.ndarray, course: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Dead-reckoned GPS (lat_deg, lon_deg) along the course at speed_kn (trapezoid rule)."""
    v = sc.speed_kn * KNOT_M_S
    dn = v * np.cos(course)
    de = v * np.sin(course)
    dt = np.diff(t, prepend=t[:1])
    north = np.cumsum(0.5 * (dn + np.concatenate([dn[:1], dn[:-1]])) * dt)
    east = np.cumsum(0.5 * (de + np.concatenate([de[:1], de[:-1]])) * dt)
    lat = sc.lat_deg + np.rad2deg(north / EARTH_RADIUS_M)
    lon = sc.lon_deg + np.rad2deg(east / (EARTH_RADIUS_M * np.cos(np.deg2rad(lat))))
    return lat, (lon + 180.0) % 360.0 - 180.0


def _weather(sc: Scenario, n: int) -> dict[str, np.ndarray | None]:
    out: dict[str, np.ndarray | None] = {}
    for key in ("pressure_hpa", "temp_c", "rel_humidity", "wavelength_um"):
        v = getattr(sc, key)
        out[key] = None if v is None else np.full(n, float(v))
    return out


def utc_start_datetime64(text: str) -> np.datetime64:
    """``utc_start`` as a zone-less UTC datetime64[us]: a trailing ``Z`` or an offset
    (``+08:00``) is converted to UTC by pandas first (numpy warns on zones and is deprecated
    for them), a time without a zone is UTC."""
    ts = pd.Timestamp(text)
    if ts.tzinfo is not None:
        ts = ts.tz_convert("UTC").tz_localize(None)
    return np.datetime64(ts.to_datetime64(), "us")


def _utc_strings(sc: Scenario, t_us: np.ndarray) -> np.ndarray:
    """ISO 8601 UTC of each sighting to the microsecond (what the session file holds)."""
    t0 = utc_start_datetime64(sc.utc_start)
    return np.datetime_as_string(t0 + t_us.astype("timedelta64[us]"), unit="us")


def _star_azel(stars: list, utc: np.ndarray, lat, lon, height, weather) -> tuple:
    """Reference az/el (rad) through the astrometry module, exactly as the session reader calls
    it: catalogue values of each star, the UTC parsed back from the file's text
    (datetime64[ns]), the position and weather columns, no Earth-orientation override."""

    utc = np.asarray(utc).astype("datetime64[ns]")

    az, el, warns = astrometry.star_azel(
        np.array([s.ra_deg for s in stars]),
        np.array([s.dec_deg for s in stars]),
        np.array([s.pmra_masyr for s in stars]),
        np.array([s.pmdec_masyr for s in stars]),
        np.array([s.parallax_mas for s in stars]),
        utc,
        lat,
        lon,
        height,
        pressure_hpa=weather["pressure_hpa"],
        temp_c=weather["temp_c"],
        rel_humidity=weather["rel_humidity"],
        wavelength_um=weather["wavelength_um"],
    )
    return np.asarray(az, dtype=float), np.asarray(el, dtype=float), list(warns or [])


def _approx_elevation(candidates: list, utc, lat_deg, lon_deg, height_m: float) -> np.ndarray:
    """Elevation (rad) of every candidate star at every pass start, (n_pass, m), for choosing
    stars only (to ~1 arcmin: no refraction, no Earth orientation): one ERFA astrometry
    context per pass (``erfa.apco13``) applied to all stars (``atciq``, ``atioq``), which is
    ~50 times cheaper than ``atco13`` per star and pass. The readings themselves always use the
    exact :func:`inscal_fg.astrometry.star_azel`."""
    import erfa

    d1, d2 = astrometry.utc_to_jd(np.asarray(utc).astype("datetime64[ns]"))
    zero = np.zeros_like(d1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", erfa.ErfaWarning)  # dubious year: star_azel reports it
        astrom, _ = erfa.apco13(
            d1, d2, zero, np.deg2rad(lon_deg), np.deg2rad(lat_deg), height_m, zero, zero,
            zero, zero, zero, 0.55,
        )  # fmt: skip
    mas = ARCSEC / 1000.0
    ra = np.deg2rad([s.ra_deg for s in candidates])
    dec = np.deg2rad([s.dec_deg for s in candidates])
    pr = np.nan_to_num([s.pmra_masyr for s in candidates]) * mas / np.cos(dec)
    pd_ = np.nan_to_num([s.pmdec_masyr for s in candidates]) * mas
    px = np.nan_to_num([s.parallax_mas for s in candidates]) / 1000.0
    ri, di = erfa.atciq(ra, dec, pr, pd_, px, 0.0, astrom[:, None])
    _, zob, _, _, _ = erfa.atioq(ri, di, astrom[:, None])
    return 0.5 * np.pi - zob


def _choose_stars(sc: Scenario, rng: np.random.Generator, pass_utc, pass_lat, pass_lon) -> list:
    """One catalogue star per pass, visible (min_el..max_el) at the pass start: the user's
    list in turn, or a random visible star other than the previous one."""

    if sc.stars:
        try:
            candidates = [catalog.resolve_star(s) for s in sc.stars]
        except catalog.UnknownStarError as err:
            raise InputError(f"scenario {sc.name!r}: stars: {err}") from None
    else:
        candidates = list(catalog.all_stars())
    el = _approx_elevation(candidates, pass_utc, pass_lat, pass_lon, sc.height_m)
    visible = (el >= sc.min_el_deg * _DEG) & (el <= sc.max_el_deg * _DEG)
    m = len(candidates)
    chosen: list = []
    last = -1
    for p in range(len(pass_utc)):
        idx = np.flatnonzero(visible[p])
        if idx.size == 0:
            raise InputError(
                f"scenario {sc.name!r}: no star of the "
                f"{'given list' if sc.stars else 'catalogue'} between {sc.min_el_deg} and "
                f"{sc.max_el_deg} deg elevation at {pass_utc[p]}; change utc_start, the site, "
                "the stars or the elevation window"
            )
        if sc.stars:  # cycle through the user's list, skipping stars that are not up
            order = [(last + 1 + q) % m for q in range(m)]
            pick = next(q for q in order if visible[p, q])
        else:
            if idx.size > 1:
                idx = idx[idx != last]
            pick = int(rng.choice(idx))
        chosen.append(candidates[pick])
        last = pick
    return chosen


def rng_process(rng: np.random.Generator, name: str) -> np.random.Generator:
    """The stream of one term's process: seeded by the drift stream and the term's name (so a
    process added to a scenario leaves the other tracks of the seed unchanged)."""
    ss = rng.bit_generator.seed_seq
    word = int.from_bytes(name.encode()[:16].ljust(16, b"\0"), "little")
    seq = np.random.SeedSequence(ss.entropy, spawn_key=(*ss.spawn_key, word))
    return np.random.default_rng(seq)


def _knots(sc: Scenario, t_end: float) -> np.ndarray:
    n_knot = int(math.ceil(t_end / sc.drift_knot_s)) + 1
    return np.arange(n_knot) * sc.drift_knot_s


def _truth_names(sc: Scenario) -> tuple[str, ...]:
    """The INS model's and the basic theodolite parameters, then any further term of the term
    table the scenario gives a value or a drift (e.g. a harmonic HASA2)."""
    base = frames.INS_PARAMS[sc.ins_model] + frames.THEODOLITE_PARAMS
    extra = [
        n
        for n in (*sc.params_arcsec, *sc.drift_arcsec_per_sqrt_s, *parse_process(sc.process))
        if n not in base
    ]
    return base + tuple(dict.fromkeys(extra))


def _truth_tracks(
    sc: Scenario, rng: np.random.Generator, t_end: float
) -> tuple[dict[str, float], dict[str, dict[str, list[float]]]]:
    """Constant values and knot tracks (arcsec) of every parameter of the model."""
    names = _truth_names(sc)
    const = {name: float(sc.params_arcsec.get(name, 0.0)) for name in names}
    series: dict[str, dict[str, list[float]]] = {}
    level = frames.INS_PARAMS[sc.ins_model][:2]  # droll, dpitch | eps_n, eps_e
    schuler = sc.schuler_amp_arcsec != 0.0
    processes = parse_process(sc.process)
    varying = [n for n in names if sc.drift_arcsec_per_sqrt_s.get(n, 0.0) != 0.0]
    varying += [n for n in level if schuler and n not in varying]
    varying += [n for n in processes if n not in varying]
    if not varying:
        return const, series
    tk = _knots(sc, t_end)
    phase = rng.uniform(0.0, 2.0 * np.pi)
    for name in names:
        if name not in varying:
            continue
        value = np.full(tk.shape, const[name])
        q = sc.drift_arcsec_per_sqrt_s.get(name, 0.0)
        if q:
            steps = rng.normal(0.0, q * math.sqrt(sc.drift_knot_s), tk.size - 1)
            value[1:] += np.cumsum(steps)
        if schuler and name in level:
            shift = 0.0 if name == level[0] else 0.5 * np.pi  # the two axes in quadrature
            value += sc.schuler_amp_arcsec * np.sin(
                2 * np.pi * tk / SCHULER_PERIOD_S + phase + shift
            )
        if name in processes:  # its own stream: the other tracks stay those of the seed
            value += process_sample(processes[name], tk, rng_process(rng, name))
        series[name] = {"t_s": tk.tolist(), "value": value.tolist()}
    return const, series


def truth_values(truth: dict, t_s: np.ndarray, names: Sequence[str] | None = None) -> dict:
    """True parameter values (arcsec, arrays (N,)) at times ``t_s`` (s) from a truth dict:
    constants from ``params_constant``, time-varying ones linearly interpolated between the
    knots of ``series`` (exact: the simulator defines them that way)."""
    t_s = np.asarray(t_s, dtype=float)
    names = list(names if names is not None else truth["params_constant"])
    out = {}
    for name in names:
        if name in truth.get("series", {}):
            s = truth["series"][name]
            out[name] = np.interp(t_s, np.asarray(s["t_s"]), np.asarray(s["value"]))
        else:
            out[name] = np.full(t_s.shape, float(truth["params_constant"].get(name, 0.0)))
    return out


def truth_x(truth: dict, model: frames.Model, t_s: np.ndarray) -> np.ndarray:
    """Per-sighting true parameter vector (N, k) in radians, in ``model.params`` order."""
    vals = truth_values(truth, t_s, model.params)
    return np.stack([vals[name] * ARCSEC for name in model.params], -1).reshape(-1, model.k)


def simulate(scenario: Scenario, seed: int) -> tuple[pd.DataFrame, dict]:
    """Simulate a session: ``(session table, truth)``; pure and deterministic in ``seed``.

    The table has the session columns of docs/conventions.md (degrees); truth holds the
    parameters (arcsec), the noise, the time-varying tracks, the outlier rows (file rows:
    header = 1, first sighting = 2) and the settings.
    """
    sc = scenario.validated()
    if not (isinstance(seed, int | np.integer) and 0 <= int(seed) < 2**63):
        raise InputError(f"--seed {seed}: give a whole number >= 0")
    streams = np.random.default_rng(seed).spawn(7)  # child i does not depend on the count
    rng_ship, rng_sky, rng_drift, rng_noise, rng_out, rng_drop, rng_out_pass = streams

    # --- timeline and ship
    t_us, k = _timeline(sc)
    t = t_us / 1e6
    n_pass = int(k[-1]) + 1
    course = _heading_base(sc, t, k, n_pass)
    yaw_phase = rng_ship.uniform(0, 2 * np.pi)

    def true_attitude(tt: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The true roll, pitch, heading (rad) at times ``tt`` (the passes of ``k``)."""
        yaw = sc.yaw_amp_deg * _DEG * np.sin(2 * np.pi * tt / sc.yaw_period_s + yaw_phase)
        return (
            _sinusoids(tt, sc.roll_amp_deg, sc.roll_period_s, sc.roll_phase_deg),
            _sinusoids(tt, sc.pitch_amp_deg, sc.pitch_period_s, sc.pitch_phase_deg),
            _heading_base(sc, tt, k, n_pass) + yaw,
        )

    roll_true, pitch_true, heading_true = true_attitude(t)

    # --- sky: the true local-level direction of the star
    cols: dict[str, Any] = {"t_s": t}
    warns: list[str] = []
    ref_az, ref_el, star_names = _sky(sc, rng_sky, t, t_us, k, course, cols, warns)

    # --- truth parameters, per sighting
    model = frames.Model(sc.ins_model, _truth_names(sc))
    const, series = _truth_tracks(sc, rng_drift, float(t[-1]))
    truth_tmp = {"params_constant": const, "series": series}
    x = truth_x(truth_tmp, model, t)  # (N, k) rad

    # --- the INS-reported attitude (what goes into the session)
    roll_rep, pitch_rep, heading_rep = _reported_attitude(
        sc, roll_true, pitch_true, heading_true, x
    )
    # the logged INS values: with a delay, the reported attitude of t_s - latency (the exact
    # attitude functions at the shifted time); the readings below use the undelayed one
    logged, rates = _logged_attitude(sc, t, x, (roll_rep, pitch_rep, heading_rep), true_attitude)
    # --- outliers: the theodolite sighted another star, 0.1-1 deg from the logged one
    # (single sightings, or whole passes that tracked the wrong star)
    outlier, sight_az, sight_el = _outliers(sc, rng_out, rng_out_pass, k, ref_az, ref_el)

    # --- the reading: the exact model at the truth, from the REPORTED attitude
    az_read, el_read = _readings(
        sc, rng_noise, sight_az, sight_el, roll_rep, pitch_rep, heading_rep, x, model
    )
    # --- dropouts: random losses and sightings the theodolite cannot make
    keep = rng_drop.random(sc.n) >= sc.dropout_fraction
    n_random_drop = int((~keep).sum())
    reachable = (el_read >= sc.min_deck_el_deg * _DEG) & (el_read <= sc.max_deck_el_deg * _DEG)
    keep &= reachable
    if not keep.any():
        raise InputError(f"scenario {sc.name!r}: every sighting was dropped; lower the dropouts")

    if rates is not None:
        cols.update({c: np.rad2deg(rates[:, i]) for i, c in enumerate(_RATE_COLUMNS)})
    table = _table(
        sc, cols, k, star_names, az_read, el_read, *logged, ref_az, ref_el, keep,
    )  # fmt: skip
    truth = _truth(
        sc, seed, model, t, x, k, keep, outlier, course, star_names, const, series,
        n_random_drop, reachable, warns,
    )  # fmt: skip
    return table, truth


def _sky(
    sc: Scenario,
    rng_sky: np.random.Generator,
    t: np.ndarray,
    t_us: np.ndarray,
    k: np.ndarray,
    course: np.ndarray,
    cols: dict[str, Any],
    warns: list[str],
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """The true local-level direction of each sighting's star (rad) and the star names (None
    for a fixed sky); the star columns go into ``cols``, warnings into ``warns``."""
    n_pass = int(k[-1]) + 1
    star_names = None
    if sc.heading_profile == "steps" and n_pass < len(sc.heading_deg):
        used = sorted({float(h) for h in np.rad2deg(np.unique(course)) % 360.0})
        warns.append(
            f"only {n_pass} pass(es) for {len(sc.heading_deg)} headings: the ship sails only "
            f"{', '.join(f'{h:g}' for h in used)} deg; raise n or shorten pass_duration_s"
        )
    if sc.sky == "fixed":
        j = k % len(sc.ref_az_deg)
        ref_az = np.asarray(sc.ref_az_deg, dtype=float)[j] * _DEG
        ref_el = np.asarray(sc.ref_el_deg, dtype=float)[j] * _DEG
    else:
        utc = _utc_strings(sc, t_us)
        lat, lon = _ship_track(sc, t, course)
        weather = _weather(sc, sc.n)
        first = np.flatnonzero(np.diff(k, prepend=-1))
        chosen = _choose_stars(sc, rng_sky, utc[first], lat[first], lon[first])
        stars = [chosen[p] for p in k]
        height = np.full(sc.n, float(sc.height_m))
        ref_az, ref_el, star_warns = _star_azel(stars, utc, lat, lon, height, weather)
        warns += star_warns
        star_names = np.array([s.name for s in stars])
        cols.update(utc=utc, lat_deg=lat, lon_deg=lon, height_m=height)
        cols.update({kk: v for kk, v in weather.items() if v is not None})

    return ref_az, ref_el, star_names


def _reported_attitude(
    sc: Scenario,
    roll_true: np.ndarray,
    pitch_true: np.ndarray,
    heading_true: np.ndarray,
    x: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The INS's reported roll, pitch and heading (rad) from the true attitude and the true
    INS errors ``x`` (N, k) of the scenario's INS model."""
    if sc.ins_model == "euler":
        roll_rep = roll_true + x[:, 0]  # roll_reported = roll_true + droll
        pitch_rep = pitch_true + x[:, 1]
        heading_rep = frames.wrap_2pi(heading_true + x[:, 2])
    else:
        R_true = frames.attitude_matrix(roll_true, pitch_true, heading_true)
        R_rep = frames.so3_exp(x[:, :3]) @ R_true  # R_LB_reported = Exp(eps) R_LB_true
        roll_rep, pitch_rep, heading_rep = frames.attitude_from_matrix(R_rep)

    return roll_rep, pitch_rep, heading_rep


_RATE_COLUMNS = ("ins_roll_rate_dps", "ins_pitch_rate_dps", "ins_heading_rate_dps")


def _logged_attitude(sc: Scenario, t: np.ndarray, x: np.ndarray, reported: tuple, true_attitude):
    """The INS values logged with each sighting and, if ``write_rates``, their rates (rad/s):
    the reported attitude at ``t - latency`` (``reported`` itself without a delay). The INS
    errors ``x`` are taken at ``t`` (a random walk moves nothing in a few ms)."""
    latency_s = sc.params_arcsec.get(frames.LATENCY, 0.0) * 1e-3

    def at(tt: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return _reported_attitude(sc, *true_attitude(tt), x)

    logged = at(t - latency_s) if latency_s else reported
    rates = None
    if sc.write_rates:
        h = _RATE_STEP_S
        plus, minus = at(t - latency_s + h), at(t - latency_s - h)
        rates = np.stack(
            [
                (plus[0] - minus[0]) / (2 * h),
                (plus[1] - minus[1]) / (2 * h),
                frames.wrap_pi(plus[2] - minus[2]) / (2 * h),
            ],
            -1,
        )
    return logged, rates


def _outliers(
    sc: Scenario,
    rng_out: np.random.Generator,
    rng_out_pass: np.random.Generator,
    k: np.ndarray,
    ref_az: np.ndarray,
    ref_el: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Which sightings are of another star, and the directions actually sighted (rad)."""
    n_pass = int(k[-1]) + 1
    outlier = rng_out.random(sc.n) < sc.outlier_fraction
    m = int(outlier.sum())
    d = rng_out.uniform(sc.outlier_min_deg, sc.outlier_max_deg, m) * _DEG
    beta = rng_out.uniform(0.0, 2.0 * np.pi, m)
    if sc.outlier_pass_fraction > 0:
        bad_pass = rng_out_pass.random(n_pass) < sc.outlier_pass_fraction
        d_pass = rng_out_pass.uniform(sc.outlier_min_deg, sc.outlier_max_deg, n_pass) * _DEG
        beta_pass = rng_out_pass.uniform(0.0, 2.0 * np.pi, n_pass)
        d_all, beta_all = np.zeros(sc.n), np.zeros(sc.n)
        d_all[outlier], beta_all[outlier] = d, beta
        in_bad = bad_pass[k]
        d_all[in_bad], beta_all[in_bad] = d_pass[k[in_bad]], beta_pass[k[in_bad]]
        outlier = outlier | in_bad
        d, beta = d_all[outlier], beta_all[outlier]
    sight_az, sight_el = ref_az.copy(), ref_el.copy()
    if outlier.any():
        sight_el[outlier] = ref_el[outlier] + d * np.cos(beta)
        sight_az[outlier] = ref_az[outlier] + d * np.sin(beta) / np.cos(ref_el[outlier])

    return outlier, sight_az, sight_el


def _readings(
    sc: Scenario,
    rng_noise: np.random.Generator,
    sight_az: np.ndarray,
    sight_el: np.ndarray,
    roll_rep: np.ndarray,
    pitch_rep: np.ndarray,
    heading_rep: np.ndarray,
    x: np.ndarray,
    model: frames.Model,
) -> tuple[np.ndarray, np.ndarray]:
    """The theodolite's readings (rad): the exact model at the truth, plus white noise."""
    az_read, el_read = np.empty(sc.n), np.empty(sc.n)
    for a in range(0, sc.n, _CHUNK):  # chunks keep the (N, 3, 3) temporaries in cache
        c = slice(a, a + _CHUNK)
        az_read[c], el_read[c], _ = frames.predict_reading(
            sight_az[c], sight_el[c], roll_rep[c], pitch_rep[c], heading_rep[c], x[c], model
        )
    # white noise of sigma on the sky: the azimuth angle gets sigma / cos(E)
    sigma = sc.sigma_arcsec * ARCSEC
    noise = rng_noise.standard_normal((sc.n, 2)) * sigma
    az_read = frames.wrap_2pi(az_read + noise[:, 0] / np.cos(el_read))
    el_read = el_read + noise[:, 1]

    return az_read, el_read


def _table(
    sc: Scenario,
    cols: dict[str, Any],
    k: np.ndarray,
    star_names: np.ndarray | None,
    az_read: np.ndarray,
    el_read: np.ndarray,
    roll_rep: np.ndarray,
    pitch_rep: np.ndarray,
    heading_rep: np.ndarray,
    ref_az: np.ndarray,
    ref_el: np.ndarray,
    keep: np.ndarray,
) -> pd.DataFrame:
    """The session table (file columns, degrees) of the kept sightings."""
    cols["pass_id"] = k + 1  # runs/passes numbered from 1
    if star_names is not None:
        cols["star"] = star_names
    cols.update(
        theo_az_deg=np.rad2deg(az_read),
        theo_el_deg=np.rad2deg(el_read),
        ins_roll_deg=np.rad2deg(roll_rep),
        ins_pitch_deg=np.rad2deg(pitch_rep),
        ins_heading_deg=np.rad2deg(heading_rep),
    )
    if sc.sky == "fixed" or sc.write_ref:
        cols.update(ref_az_deg=np.rad2deg(frames.wrap_2pi(ref_az)), ref_el_deg=np.rad2deg(ref_el))
    if sc.write_sigma:
        cols.update(
            sigma_az_arcsec=sc.sigma_arcsec / np.cos(el_read),
            sigma_el_arcsec=np.full(sc.n, sc.sigma_arcsec),
        )
    order = [
        "t_s", "utc", "pass_id", "star", "theo_az_deg", "theo_el_deg", "ins_roll_deg",
        "ins_pitch_deg", "ins_heading_deg", "lat_deg", "lon_deg", "height_m", "pressure_hpa",
        "temp_c", "rel_humidity", "wavelength_um", "ref_az_deg", "ref_el_deg", "sigma_az_arcsec",
        "sigma_el_arcsec", *_RATE_COLUMNS,
    ]  # fmt: skip
    table = pd.DataFrame({c: cols[c] for c in order if c in cols}).iloc[np.flatnonzero(keep)]
    table = table.reset_index(drop=True)

    return table


def _truth(
    sc: Scenario,
    seed: int,
    model: frames.Model,
    t: np.ndarray,
    x: np.ndarray,
    k: np.ndarray,
    keep: np.ndarray,
    outlier: np.ndarray,
    course: np.ndarray,
    star_names: np.ndarray | None,
    const: dict[str, float],
    series: dict[str, Any],
    n_random_drop: int,
    reachable: np.ndarray,
    warns: list[str],
) -> dict[str, Any]:
    """The truth file's object: parameters (arcsec), tracks, outlier rows, passes, settings."""
    kept_t = t[keep]
    x_kept = x[keep]
    mean = {name: float(np.mean(x_kept[:, i]) / ARCSEC) for i, name in enumerate(model.params)}
    processes = parse_process(sc.process)  # a process's term is its constant (the mounting)
    params = {
        name: (mean[name] if name in series and name not in processes else const[name])
        for name in model.params
    }
    rows = np.flatnonzero(outlier[keep]) + 2  # header = row 1
    kk = k[keep]
    starts = np.flatnonzero(np.diff(kk, prepend=-1))  # first kept sighting of each pass
    ends = np.append(starts[1:], kk.size) - 1
    course_kept = np.rad2deg(frames.wrap_2pi(course[keep]))
    names_kept = None if star_names is None else star_names[keep]
    passes = [
        {
            "pass_id": int(kk[a] + 1),
            "first_row": int(a + 2),
            "last_row": int(b + 2),
            "t_start_s": float(kept_t[a]),
            "heading_deg": float(course_kept[a]),
            "star": None if names_kept is None else str(names_kept[a]),
        }
        for a, b in zip(starts, ends, strict=True)
    ]
    truth = {
        "format": TRUTH_FORMAT,
        "scenario": sc.name,
        "seed": int(seed),
        "ins_model": sc.ins_model,
        "params": params,
        "params_constant": const,
        "sigma_arcsec": sc.sigma_arcsec,
        "n_sightings": int(keep.sum()),
        "series": series,
        **({"process": {k: v.to_json() for k, v in processes.items()}} if processes else {}),
        "outlier_rows": rows.tolist(),
        "dropped": {
            "random": n_random_drop,
            "out_of_deck_elevation_range": int((~reachable).sum()),
        },
        "passes": passes,
        "warnings": list(dict.fromkeys(warns)),
        "settings": dataclasses.asdict(sc),
    }
    return truth


# --------------------------------------------------------------------------------------------
# Files
# --------------------------------------------------------------------------------------------
def truth_path(session_path: str) -> str:
    """``S.csv`` -> ``S.truth.json`` (any other name: ``NAME.truth.json``)."""
    base = session_path[:-4] if session_path.lower().endswith(".csv") else session_path
    return base + ".truth.json"


def session_csv_text(table: pd.DataFrame) -> str:
    """The session file's text: shortest round-trip floats, ``\\n`` line ends."""
    return table.to_csv(index=False, lineterminator="\n")


def truth_json_text(truth: dict) -> str:
    return json.dumps(truth, indent=1) + "\n"


def _atomic_write(path: str, text: str) -> None:

    atomic_write_text(path, text)


def write_session(table: pd.DataFrame, truth: dict, out: str, force: bool = False) -> str:
    """Write the session CSV and its truth JSON beside it, each atomically; refuse to overwrite
    an existing file unless ``force``. Returns the truth file's path."""
    tpath = truth_path(out)
    if not force:
        for p in (out, tpath):
            if os.path.exists(p):
                raise InputError(f"{p}: exists; choose another --out or pass --force")
    d = os.path.dirname(os.path.abspath(out))
    if not os.path.isdir(d):
        raise InputError(f"{out}: directory {d} does not exist; create it or choose another --out")
    csv_text = session_csv_text(table)
    json_text = truth_json_text(truth)
    _atomic_write(tpath, json_text)
    _atomic_write(out, csv_text)
    return tpath


def read_truth(path: str) -> dict:
    """Load a truth JSON written by the simulator (a file that is not one: InputError)."""

    try:
        with open(path, encoding="utf-8") as f:
            truth = json.load(f)
    except OSError as err:
        raise InputError(
            located(path, None, None, f"cannot read ({err.strerror})", "check the file")
        ) from None
    except UnicodeDecodeError:
        raise InputError(
            located(path, None, None, "not UTF-8 text", "give the truth file as UTF-8 JSON")
        ) from None
    except json.JSONDecodeError as err:
        raise InputError(
            located(path, err.lineno, None, f"not valid JSON ({err.msg})", "give a truth file")
        ) from None
    if not isinstance(truth, dict) or truth.get("format") != TRUTH_FORMAT:
        raise InputError(
            f'{path}: not a truth file written by inscal_fg.simulate (no "format": '
            f'"{TRUTH_FORMAT}"); give a truth file the simulator wrote'
        )
    return truth


# --------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------
def kind_text(kind: str) -> str:
    """What a setting of the declared type ``kind`` takes, in words (not Python's type names)."""
    if kind.startswith("tuple[float"):
        return "numbers separated by commas, e.g. 0,90,180"
    if kind.startswith("tuple"):
        return "names separated by commas"
    if kind.startswith("dict"):
        return "a table of NAME = number"
    if kind == "bool":
        return "true or false"
    if kind.startswith("int"):
        return "a whole number"
    if kind.startswith("float"):
        return "a number" + (" or none" if "None" in kind else "")
    return "a text"


def _parse_value(name: str, text: str) -> Any:
    """Parse ``--set name=text`` by the field's declared type."""
    kinds = {f.name: str(f.type) for f in dataclasses.fields(Scenario)}
    own = ("params_arcsec", "drift_arcsec_per_sqrt_s", "process")  # their own options
    if name not in kinds or name in (*own, "name"):
        raise InputError(
            f"--set {name}=...: unknown setting; use one of "
            + " ".join(k for k in kinds if k not in own)
            + " (parameters: --param NAME=ARCSEC, drift: --drift NAME=Q, processes: --process "
            "NAME=gm2:...)"
        )
    kind = kinds[name]
    try:
        if kind.startswith("tuple[float"):
            return tuple(float(v) for v in text.split(",") if v.strip())
        if kind.startswith("tuple[str"):
            return tuple(v.strip() for v in text.split(",") if v.strip())
        if kind == "bool":
            if text.lower() in ("1", "true", "yes", "on"):
                return True
            if text.lower() in ("0", "false", "no", "off"):
                return False
            raise ValueError(text)
        if "None" in kind and text.lower() in ("none", ""):
            return None
        if kind == "int":
            return int(text)
        if kind.startswith("float"):
            return float(text)
        return text
    except ValueError:
        raise InputError(f"--set {name}={text}: give {kind_text(kind)}") from None


def build_scenario(args: argparse.Namespace) -> Scenario:
    """The scenario of the command line: the preset, then named options, then ``--set``."""
    overrides: dict[str, Any] = {}
    for opt in ("n", "rate_hz", "sigma_arcsec", "ins_model", "utc_start", "outlier_fraction"):
        if getattr(args, opt) is not None:
            overrides[opt] = getattr(args, opt)
    if args.write_ref:
        overrides["write_ref"] = True
    for item in args.set or []:
        key, sep, val = item.partition("=")
        if not sep:
            raise InputError(f"--set {item}: expected key=value")
        overrides[key.strip()] = _parse_value(key.strip(), val.strip())
    if args.scenario not in PRESETS:
        raise InputError(f"unknown scenario {args.scenario!r}; use one of {', '.join(PRESETS)}")
    base = preset(args.scenario, **{k: v for k, v in overrides.items() if k == "ins_model"})
    params = name_values(args.param or [], "--param", example="eps_n=12")
    overrides["params_arcsec"] = {**base.params_arcsec, **params}
    overrides["drift_arcsec_per_sqrt_s"] = {
        **base.drift_arcsec_per_sqrt_s,
        **name_values(
            args.drift or [], "--drift", example="eps_e=0.1", unit="arcsec per sqrt(second)"
        ),
    }
    if args.process:  # replaces the preset's processes of the terms it names
        given = parse_process(args.process)
        kept = [t for t in base.process if next(iter(parse_process([t]))) not in given]
        overrides["process"] = tuple(kept) + tuple(args.process)
    return preset(args.scenario, **overrides)


def main(argv: Sequence[str] | None = None, prog: str = "python -m inscal_fg.simulate") -> int:
    p = argparse.ArgumentParser(
        prog=prog,
        description="Simulate a star-sighting calibration session and its truth (S.truth.json).",
    )
    p.add_argument(
        "--scenario",
        default="cruise",
        help=f"preset: {', '.join(PRESETS)}; several instruments/nights: {', '.join(SHIP_PRESETS)}",
    )
    p.add_argument(
        "--out",
        help="session CSV to write (truth goes to OUT.truth.json); '-': the session to standard "
        "output, no truth file",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--n", type=int, help="number of sightings (before dropouts)")
    p.add_argument("--rate-hz", dest="rate_hz", type=float)
    p.add_argument("--sigma-arcsec", dest="sigma_arcsec", type=float)
    p.add_argument("--ins-model", dest="ins_model", choices=("euler", "level"))
    p.add_argument("--utc-start", dest="utc_start")
    p.add_argument("--outlier-fraction", dest="outlier_fraction", type=float)
    p.add_argument("--param", action="append", metavar="NAME=ARCSEC", help="a true parameter")
    p.add_argument("--drift", action="append", metavar="NAME=Q", help="random walk, arcsec/sqrt(s)")
    p.add_argument(
        "--process",
        action="append",
        metavar="NAME=KIND:K=V,...",
        help="a Gauss-Markov process of a term, e.g. tilt_bow=gm2:zeta=0.1,period_s=8,"
        "sigma_arcsec=5 (compare's syntax; docs/drift.md)",
    )
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="any Scenario setting")
    p.add_argument("--write-ref", action="store_true", help="also write ref_az_deg ref_el_deg")
    p.add_argument("--force", action="store_true", help="overwrite existing files")
    p.add_argument("--list", action="store_true", help="list the presets and exit")

    return run(p, lambda args: _main(p, args), argv)


def _main(p: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    if args.list:
        for name, s in {**PRESETS, **SHIP_PRESETS}.items():
            print(f"{name:14s} {s.get('description', '')}")
        return 0
    if args.out is None:
        p.error("--out is required")

    check_paths({"--out": args.out})
    if args.scenario in SHIP_PRESETS:
        if to_stdout(args.out):
            raise InputError(
                f"--out {args.out}: the {args.scenario!r} preset writes one session file per "
                "night; give a file name"
            )
        return _main_ship(args)
    sc = build_scenario(args)
    table, truth = simulate(sc, args.seed)
    if to_stdout(args.out):  # '-': the session CSV alone on stdout, no truth file
        atomic_write_text(args.out, session_csv_text(table))
        for note in truth["warnings"]:
            print(f"warning: {note}", file=sys.stderr)
        return 0
    tpath = write_session(table, truth, args.out, force=args.force)
    print(
        f"wrote {args.out} ({len(table)} sightings, scenario {sc.name}, seed {args.seed}) "
        f"and {tpath}"
    )
    for note in truth["warnings"]:
        print(f"warning: {note}", file=sys.stderr)
    return 0


# --------------------------------------------------------------------------------------------
# Several instruments, several nights (docs/joint.md)
# --------------------------------------------------------------------------------------------
SHIP_PRESETS: dict[str, dict[str, Any]] = {
    "two-instruments": dict(
        description=(
            "cruise geometry (1200 sightings, stars, four headings), two theodolites T1 and T2 "
            "sighting every star at the same times, each with its own mounting and reading "
            "errors, one INS; 3 arcsec noise; level INS model."
        ),
        base="cruise",
        nights=({"eps_n": 30.0, "eps_e": -20.0, "eps_d": 40.0},),
    ),
    "two-nights": dict(
        description=(
            "two nights of cruise geometry (1200 sightings each, one day apart), two "
            "theodolites T1 and T2; the INS biases change between the nights (a power cycle), "
            "the mountings and reading errors do not; 3 arcsec noise; level INS model."
        ),
        base="cruise",
        nights=(
            {"eps_n": 30.0, "eps_e": -20.0, "eps_d": 40.0},
            {"eps_n": -12.0, "eps_e": 25.0, "eps_d": -35.0},
        ),
    ),
}
"""Presets of several instruments and nights: ``base`` (a :data:`PRESETS` name), ``nights`` (the
INS truth of each night, arcsec), ``instruments`` (theodolite truth of each, arcsec; default
:data:`SHIP_INSTRUMENTS`)."""

SHIP_INSTRUMENTS: dict[str, dict[str, float]] = {
    "T1": {"tilt_bow": 20.0, "tilt_stbd": -15.0, "c": 8.0, "b": -5.0, "g": 30.0, "h": -12.0},
    "T2": {"tilt_bow": -10.0, "tilt_stbd": 25.0, "c": -6.0, "b": 9.0, "g": -45.0, "h": 18.0},
}
"""The two theodolites of the ship presets (arcsec)."""

SHIP_BASE: dict[str, Any] = dict(
    n=1200,
    ins_model="level",
    drift_arcsec_per_sqrt_s={},
    schuler_amp_arcsec=0.0,
    outlier_fraction=0.0,
    outlier_pass_fraction=0.0,
    dropout_fraction=0.0,
)
"""Overrides of the base preset for the ship presets (constant biases: the joint solve's truth
is then exact)."""


def simulate_ship(
    name: str,
    seed: int,
    instruments: dict[str, dict[str, float]] | None = None,
    nights: Sequence[dict[str, float]] | None = None,
    **overrides: Any,
) -> list[tuple[pd.DataFrame, dict]]:
    """Sessions of several instruments on one INS, one per night: ``[(table, truth), ...]``.

    Each night is the base preset's ship and sky (:func:`simulate` with the night's INS truth,
    its own seed ``seed * 1000 + night``, the start a day later per night); every instrument
    sights every star of it at the same times: its reading is :func:`frames.predict_reading`
    of the same true direction and reported attitude with the night's INS truth and the
    instrument's own theodolite truth, then its own white noise (seeded by
    ``(seed, night, instrument)``). Rows are ordered by time, instruments interleaved; the
    ``instrument`` column names them. Truth: ``params`` holds the INS values unqualified and the
    theodolite values as ``NAME@INSTRUMENT`` (docs/joint.md), ``instruments`` each one's values.
    """
    if name not in SHIP_PRESETS:
        raise InputError(f"unknown scenario {name!r}; use one of {', '.join(SHIP_PRESETS)}")
    spec = SHIP_PRESETS[name]
    instruments = dict(instruments or SHIP_INSTRUMENTS)
    nights = list(nights or spec["nights"])
    out = []
    for m, ins_truth in enumerate(nights):
        settings = {**SHIP_BASE, **overrides}
        sigma = float(settings.pop("sigma_arcsec", PRESETS[spec["base"]].get("sigma_arcsec", 1.0)))
        start = np.datetime64(settings.pop("utc_start", Scenario.utc_start)) + np.timedelta64(
            m, "D"
        )
        sc = preset(
            spec["base"],
            **settings,
            params_arcsec=dict(ins_truth),
            sigma_arcsec=0.0,
            write_ref=True,
            utc_start=str(start),
        )
        base, truth0 = simulate(sc, seed * 1000 + m)
        model = frames.Model(
            sc.ins_model, frames.INS_PARAMS[sc.ins_model] + frames.THEODOLITE_PARAMS
        )
        ref_az = np.deg2rad(base["ref_az_deg"].to_numpy())
        ref_el = np.deg2rad(base["ref_el_deg"].to_numpy())
        att = [
            np.deg2rad(base[c].to_numpy())
            for c in ("ins_roll_deg", "ins_pitch_deg", "ins_heading_deg")
        ]
        tables = []
        # the night's INS truth per sighting (its drift tracks, if any) plus the instrument's
        x_ins = truth_x(truth0, model, base["t_s"].to_numpy())
        for i, (inst, theo) in enumerate(instruments.items()):
            x = x_ins + np.array([theo.get(p, 0.0) for p in model.params]) * ARCSEC
            az, el, _ = frames.predict_reading(ref_az, ref_el, *att, x, model)
            rng = np.random.default_rng([seed, m, i])
            noise = rng.standard_normal((az.size, 2)) * sigma * ARCSEC
            t = base.copy()
            t["theo_az_deg"] = np.rad2deg(frames.wrap_2pi(az + noise[:, 0] / np.cos(el)))
            t["theo_el_deg"] = np.rad2deg(el + noise[:, 1])
            t.insert(1, "instrument", inst)
            t["_order"] = np.arange(len(t)) * len(instruments) + i
            tables.append(t)
        table = (
            pd.concat(tables).sort_values("_order").drop(columns="_order").reset_index(drop=True)
        )
        params = {k: float(truth0["params"][k]) for k in frames.INS_PARAMS[sc.ins_model]}
        for inst, theo in instruments.items():
            for p in frames.THEODOLITE_PARAMS:
                params[f"{p}@{inst}"] = float(theo.get(p, 0.0))
        truth = dict(truth0)
        truth.update(
            scenario=name,
            seed=int(seed),
            night=m + 1,
            params=params,
            params_constant={**truth0["params_constant"], **params},
            sigma_arcsec=sigma,
            n_sightings=int(len(table)),
            instruments={k: dict(v) for k, v in instruments.items()},
            outlier_rows=[],
            passes=[],
        )
        out.append((table, truth))
    return out


def _main_ship(args: argparse.Namespace) -> int:
    """``--scenario two-nights --out S.csv``: ``S-1.csv``, ``S-2.csv``, ... (one per night) and
    their truth files; the named options (``--n``, ``--sigma-arcsec``, ...) apply to each
    night. ``--param``, ``--drift`` and ``--set`` are not taken here (docs/joint.md)."""
    if args.param or args.drift or args.set:
        raise InputError(
            f"--param/--drift/--set: not taken by the {args.scenario!r} preset; use "
            "inscal_fg.simulate.simulate_ship(..., instruments=..., nights=...) from Python"
        )
    overrides: dict[str, Any] = {}
    for opt in ("n", "rate_hz", "sigma_arcsec", "utc_start", "outlier_fraction"):
        if getattr(args, opt) is not None:
            overrides[opt] = getattr(args, opt)
    if args.ins_model is not None and args.ins_model != "level":
        raise InputError(f"--ins-model {args.ins_model}: the {args.scenario!r} preset is level")
    nights = simulate_ship(args.scenario, args.seed, **overrides)
    base = args.out[:-4] if args.out.lower().endswith(".csv") else args.out
    outs = [f"{base}-{m + 1}.csv" for m in range(len(nights))]
    if not args.force:
        for o in outs:
            for q in (o, truth_path(o)):
                if os.path.exists(q):
                    raise InputError(f"{q}: exists; choose another --out or pass --force")
    for o, (table, truth) in zip(outs, nights, strict=True):
        tpath = write_session(table, truth, o, force=True)
        print(
            f"wrote {o} ({len(table)} sightings, scenario {args.scenario} night "
            f"{truth['night']}, seed {args.seed}) and {tpath}"
        )
    return 0


if __name__ == "__main__":
    from ..plumbing.allocator import tune_for_command

    tune_for_command()  # the command line's allocator settings (docs/compare.md)
    sys.exit(main())
