"""Fast synthetic sessions for the runner's own tests and the scaling study.

No astrometry: star directions are drawn at random over the sky (azimuth uniform, elevation in
a band) and the readings are frames.predict_reading at the true parameters plus white noise, so
a million sightings take well under a second to make. The simulator (inscal_fg.simulate) makes
the realistic sessions of the accuracy studies; this module only needs the physics of frames.py.
"""

from __future__ import annotations

import numpy as np
from inscal_fg.frames import ARCSEC, Model
from inscal_fg.session import Session

from inscal_fg import frames

TRUTH_ARCSEC: dict[str, float] = {
    "droll": 50.0,
    "dpitch": 100.0,
    "dheading": -40.0,
    "eps_n": 30.0,
    "eps_e": -20.0,
    "eps_d": 25.0,
    "tilt_bow": 12.0,
    "tilt_stbd": -8.0,
    "c": 15.0,
    "b": -10.0,
    "g": 20.0,
    "h": -5.0,
    "tf": 3.0,
    "tx": 2.0,
}
"""True error values (arcsec) of the synthetic sessions."""


def synthetic_session(
    n: int,
    seed: int,
    model: Model,
    *,
    sigma_arcsec: float = 3.0,
    rate_hz: float = 10.0,
    headings_deg: tuple[float, ...] = (0.0, 90.0, 200.0, 300.0),
    roll_amp_deg: float = 8.0,
    pitch_amp_deg: float = 3.0,
    el_range_deg: tuple[float, float] = (15.0, 75.0),
    truth_arcsec: dict[str, float] | None = None,
    pass_len: int = 1,
) -> tuple[Session, np.ndarray]:
    """``n`` sightings of random directions from a rolling ship on a few headings.

    ``pass_len`` > 1 groups the sightings in passes of that many consecutive sightings on one
    direction (``pass_id`` set), as the paper's per-pass filter needs; 1 draws a new direction
    for every sighting.

    Time ``t = i / rate_hz``; the session is split into equal legs on ``headings_deg``; roll
    ``roll_amp sin(2 pi t / 8 s + phase)``, pitch ``pitch_amp sin(2 pi t / 6 s + phase)``
    (reported attitude, i.e. what the INS logs). Readings: the exact model at the truth plus
    white noise of ``sigma_arcsec`` on the azimuth and elevation readings (the session carries
    those sigmas). Returns the session and the true parameter vector (rad, ``model.params``).
    """
    rng = np.random.default_rng(seed)
    truth = TRUTH_ARCSEC if truth_arcsec is None else truth_arcsec
    x_true = frames.params_vector(model, truth)
    t_s = np.arange(n) / rate_hz
    leg = np.minimum((np.arange(n) * len(headings_deg)) // max(n, 1), len(headings_deg) - 1)
    heading = np.radians(np.asarray(headings_deg)[leg]) + rng.normal(0.0, np.radians(0.2), n)
    ph_r, ph_p = rng.uniform(0.0, 2.0 * np.pi, 2)
    roll = np.radians(roll_amp_deg) * np.sin(2.0 * np.pi * t_s / 8.0 + ph_r)
    pitch = np.radians(pitch_amp_deg) * np.sin(2.0 * np.pi * t_s / 6.0 + ph_p)
    n_dir = -(-n // pass_len)
    pass_id = np.arange(n) // pass_len
    ref_az = rng.uniform(0.0, 2.0 * np.pi, n_dir)[pass_id]
    lo, hi = np.radians(el_range_deg)
    ref_el = np.arcsin(rng.uniform(np.sin(lo), np.sin(hi), n_dir))[pass_id]  # uniform on the sky
    az, el, _ = frames.predict_reading(ref_az, ref_el, roll, pitch, heading, x_true, model)
    sigma = sigma_arcsec * ARCSEC
    az = frames.wrap_2pi(az + rng.normal(0.0, sigma, n))
    el = el + rng.normal(0.0, sigma, n)
    session = Session(
        path=None,
        row=np.arange(n) + 2,
        t_s=t_s,
        theo_az=az,
        theo_el=el,
        roll=roll,
        pitch=pitch,
        heading=frames.wrap_2pi(heading),
        ref_az=ref_az,
        ref_el=ref_el,
        sigma_az=np.full(n, sigma),
        sigma_el=np.full(n, sigma),
        pass_id=pass_id if pass_len > 1 else None,
    )
    return session, x_true


def synthetic_trial(seed: int, n: int = 300, ins_model: str = "level") -> list[dict[str, float]]:
    """One small calibration trial (a test fixture for the runner): make a synthetic session,
    solve it with scipy least squares, return one row per parameter with the error and sigma
    (arcsec)."""
    from .baselines import scipy_solve

    model = Model(ins_model, frames.DEFAULT_PARAMS[ins_model])
    session, x_true = synthetic_session(n, seed, model)
    est = scipy_solve(session, model)
    sig = est.sigma()
    return [
        {
            "seed": seed,
            "param": name,
            "err_arcsec": float((est.x[j] - x_true[j]) / ARCSEC),
            "sigma_arcsec": float(sig[j] / ARCSEC),
        }
        for j, name in enumerate(model.params)
    ]
