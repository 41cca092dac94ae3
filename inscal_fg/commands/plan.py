"""Plan a calibration: the achievable sigma of every parameter before a single star is sighted.

The Cramer-Rao bound of a planned session is ``sqrt(diag(F^-1))`` with the Fisher information
``F = sum_i J_i^T Sigma^-1 J_i + priors`` of :mod:`inscal_fg.identifiability`; the Jacobian of
the exact model (:func:`inscal_fg.frames.residual_and_jacobian`) needs only the reference
directions and the attitude, not readings. The planned geometry (stars or fixed directions,
headings, ship motion, rate, duration) is made by the simulator
(:func:`inscal_fg.simulate.simulate`, noise-free) so a plan and a simulated session of the same
scenario share one geometry.

Command line::

    python -m inscal_fg.plan                                 # the 'cruise' preset
    python -m inscal_fg.plan --scenario degenerate --ins-model level
    python -m inscal_fg.plan --headings 0,90,180,270 --n 4000 --sigma-arcsec 2 \\
        --prior tilt_stbd=0+-3 --json plan.json
    python -m inscal_fg.plan --file plan.toml                # or plan.json

A plan file (TOML or JSON) holds ``scenario`` (a preset name), any simulator ``Scenario`` setting
(``n``, ``rate_hz``, ``heading_deg``, ``roll_amp_deg``, ...), and optionally ``params`` (list),
``priors`` (``{NAME = "VALUE+-SIGMA"}`` or ``{NAME = [VALUE, SIGMA]}``) and
``undetermined_sigma_arcsec``. Fewer roll/pitch amplitudes than the scenario has components set
the remaining ones to zero (``--roll-amp-deg 0``: no roll).
Exit codes: 0 success, 2 bad input.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..estimation import simulate as sim
from ..estimation.factors import SightingData, _prior_information, parameter_information
from ..estimation.joint import format_ship_plan, plan_ship
from ..estimation.simulate import Scenario, kind_text
from ..inputs.session import Session, session_from_frame
from ..inputs.stdio import check_input_file
from ..model import frames
from ..model.frames import ARCSEC, Model
from ..model.identifiability import analyze
from ..model.limits import check_range, check_sigma_arcsec, check_weak_sigma
from ..model.priors import check_priors, parse_prior
from ..plumbing.errors import InputError
from ..plumbing.guard import run
from ..plumbing.outputs import check_paths, human_text_off, protect, stdout_taken, write_json
from .joint_cli import parse_priors


@dataclass
class PlanResult:
    """Predicted (Cramer-Rao) sigmas of a planned session.

    ``sigma_arcsec``: {NAME: arcsec or None where undetermined}; ``information`` (k, k) rad^-2
    including priors; ``identifiability``: the :func:`inscal_fg.identifiability.analyze` dict
    (weak directions, determined combinations with their predicted sigma, notes);
    ``summary``: the planned session in words."""

    model: Model
    sigma_arcsec: dict[str, float | None]
    information: np.ndarray
    identifiability: dict[str, Any]
    summary: dict[str, Any]
    sigma_consider_arcsec: dict[str, float | None] | None = None
    """With stated walks (``--consider NAME=Q``): each sigma with the walks counted (the
    consider covariance of the constant fit, :func:`consider_sigmas`); None without."""
    consider: dict[str, float] | None = None
    """The stated walks {NAME: Q arcsec/sqrt(s)}, or None."""

    def to_json(self) -> dict[str, Any]:
        units = {n: frames.PARAM_UNITS[n] for n in self.model.params if n in frames.PARAM_UNITS}
        extra: dict[str, Any] = {}
        if self.consider is not None:  # added keys, only with --consider
            extra = {
                "sigma_consider_arcsec": self.sigma_consider_arcsec,
                "consider": {"walks": dict(self.consider), "unit": "arcsec/sqrt(s)"},
            }
        return {
            "model": {"ins_model": self.model.ins_model, "params": list(self.model.params)},
            "sigma_arcsec": self.sigma_arcsec,
            **({"units": units} if units else {}),  # latency: its sigma is in ms
            "status": dict(self.identifiability.get("status", {})),
            "weak_sigma_arcsec": self.identifiability.get("weak_sigma_arcsec"),
            "identifiability": self.identifiability,
            "session": self.summary,
            **extra,
        }


def consider_sigmas(
    session: Session,
    model: Model,
    x: np.ndarray,
    F: np.ndarray,
    noise_arcsec: float,
    walks: dict[str, float],
    undetermined: Sequence[str] = (),
) -> dict[str, float | None]:
    """The predicted sigmas of the constant fit of ``session`` when the parameters ``walks``
    {NAME: Q arcsec/sqrt(s)} follow random walks of those stated intensities that the fit does
    not model: the consider covariance ``C + C S C`` (``C`` the inverse of the information
    ``F``, priors included; :func:`inscal_fg.consider.walk_covariance` on the planned
    sightings' whitened Jacobian in time order), the same as ``compare --consider NAME=Q``
    gives on the session; None where undetermined."""
    from ..diagnostics.consider import walk_covariance

    order = np.argsort(np.asarray(session.t_s, dtype=float), kind="stable")
    _, J = session.residual_and_jacobian(x, model)
    A = np.asarray(J)[order] / (noise_arcsec * ARCSEC)
    C = np.linalg.pinv(F, rcond=1e-14)
    rates = {model.index(n): q * ARCSEC for n, q in walks.items()}
    cov = C + walk_covariance(A, np.asarray(session.t_s, dtype=float)[order], C, rates)
    s = np.sqrt(np.clip(np.diag(cov), 0.0, None)) / ARCSEC
    return {nm: (None if nm in undetermined else float(s[j])) for j, nm in enumerate(model.params)}


def crlb(
    session: Session,
    model: Model,
    x: np.ndarray | None = None,
    *,
    sigma_arcsec: float | None = None,
    priors: dict[str, tuple[float, float]] | None = None,
    fixed: dict[str, float] | None = None,
    undetermined_sigma_arcsec: float = 60.0,
) -> tuple[dict[str, float | None], np.ndarray, dict[str, Any]]:
    """Cramer-Rao bound of the parameters at the geometry of ``session`` (its readings are
    used only for the cos(el) of the sky residual; a noise-free session is best).

    ``x`` (k,) rad: the assumed truth (zeros by default); noise: the session's sigmas, else
    ``sigma_arcsec`` per sky component (1 arcsec if None); ``priors`` {NAME: (value, sigma)}
    arcsec. Returns ``({NAME: sigma_arcsec or None}, information (k, k) rad^-2, analyze dict)``.
    """

    x = np.zeros(model.k) if x is None else np.asarray(x, dtype=float)
    sig = (sigma_arcsec if sigma_arcsec is not None else 1.0) * ARCSEC
    data = SightingData.from_session(session, sig, model=model, fixed=fixed)
    fixed_rad = {k: v * ARCSEC for k, v in (fixed or {}).items()} or None
    priors_rad = {k: (v * ARCSEC, s * ARCSEC) for k, (v, s) in (priors or {}).items()}
    F = parameter_information(data, model, x, fixed_rad) + _prior_information(model, priors_rad)
    ident = analyze(
        F, model.params, undetermined_sigma_arcsec=undetermined_sigma_arcsec,
        ins_model=model.ins_model,
    )  # fmt: skip
    cov = np.linalg.pinv(F, rcond=1e-14)
    s = np.sqrt(np.clip(np.diag(cov), 0.0, None)) / ARCSEC
    out = {
        nm: (None if nm in ident["undetermined"] else float(s[j]))
        for j, nm in enumerate(model.params)
    }
    return out, F, ident


def plan(
    scenario: Any = "cruise",
    *,
    model: Model | None = None,
    priors: dict[str, tuple[float, float]] | None = None,
    undetermined_sigma_arcsec: float = 60.0,
    seed: int = 0,
    duration_s: float | None = None,
    consider: dict[str, float] | None = None,
    **overrides: Any,
) -> PlanResult:
    """Predict the achievable sigmas of a planned session.

    ``scenario``: a preset name of :mod:`inscal_fg.simulate` or a ``Scenario``; ``overrides``:
    Scenario settings (``n``, ``heading_deg``, ``sigma_arcsec``, ...); ``duration_s`` instead of
    ``n``: as many sightings as the pass timeline (``pass_duration_s`` at ``rate_hz``, then
    ``slew_s``) fits into that time. ``model``: what will be
    estimated (default: the scenario's INS model with its default parameters). The truth values
    of the scenario are the linearization point; the planned noise is its ``sigma_arcsec``.
    ``seed`` only picks the catalogue stars of a star scenario. ``consider`` {NAME: Q
    arcsec/sqrt(s)}: also the sigmas with those stated walks counted (:func:`consider_sigmas`).
    """
    if isinstance(scenario, str):
        base = sim.preset(scenario)
        for axis in ("roll", "pitch"):
            amp = overrides.get(f"{axis}_amp_deg")
            m = len(overrides.get(f"{axis}_period_s", getattr(base, f"{axis}_period_s")))
            if amp is not None and not any(amp):  # no motion on this axis at all
                for part in ("amp_deg", "period_s", "phase_deg"):
                    overrides[f"{axis}_{part}"] = ()
            elif amp is not None and len(amp) < m:  # unlisted components: no motion
                overrides[f"{axis}_amp_deg"] = tuple(amp) + (0.0,) * (m - len(amp))
            if any(amp or ()) and f"{axis}_phase_deg" not in overrides:
                # the preset's phases for the components there are (zero for new ones): a
                # period list of another length must not leave the phase list behind
                ph = tuple(getattr(base, f"{axis}_phase_deg"))
                overrides[f"{axis}_phase_deg"] = ph[:m] + (0.0,) * max(0, m - len(ph))
            elif amp is None and f"{axis}_period_s" in overrides:
                n_amp = len(getattr(base, f"{axis}_amp_deg"))
                if n_amp != m:
                    raise InputError(
                        f"--set {axis}_period_s: {m} period(s) but the scenario has {n_amp} "
                        f"{axis} amplitude(s); give --{axis}-amp-deg with {m} value(s)"
                    )
                if f"{axis}_phase_deg" not in overrides:
                    ph = tuple(getattr(base, f"{axis}_phase_deg"))
                    overrides[f"{axis}_phase_deg"] = ph[:m] + (0.0,) * max(0, m - len(ph))
        sc = sim.preset(scenario, **overrides)
    else:
        sc = dataclasses.replace(scenario, **overrides).validated()

    if duration_s is not None:
        check_range(
            duration_s, 0.0, 30 * 86400.0, "--duration-s", "a planned duration of at most 30 "
            "days in seconds", low_open=True,
        )  # fmt: skip
        per_pass = max(1, int(round(sc.pass_duration_s * sc.rate_hz)))
        cycle = sc.pass_duration_s + sc.slew_s
        full, rest = divmod(float(duration_s), cycle)
        n = int(full) * per_pass + min(per_pass, int(rest * sc.rate_hz) + 1)
        sc = dataclasses.replace(sc, n=n).validated()
    noise = sc.sigma_arcsec
    if not noise > 0:
        raise InputError("sigma_arcsec of the planned session must be > 0; give the noise")
    check_sigma_arcsec(noise, "--sigma-arcsec")
    if model is None:
        model = Model(sc.ins_model, frames.DEFAULT_PARAMS[sc.ins_model])

    check_priors(model, priors)  # a prior on a parameter that is not planned: one line
    for name in consider or {}:
        if name not in model.params:
            raise InputError(
                f"--consider {name}: not a planned parameter ({' '.join(model.params)}); "
                "add it to --params or drop it"
            )
    if model.ins_model != sc.ins_model:
        sc = dataclasses.replace(sc, ins_model=model.ins_model, params_arcsec={}).validated()
    geo = dataclasses.replace(
        sc, sigma_arcsec=0.0, outlier_fraction=0.0, dropout_fraction=0.0, write_sigma=False
    )
    table, truth = sim.simulate(geo, seed)
    session = session_from_frame(table)
    x = frames.params_vector(model, truth.get("params_constant", sc.params_arcsec))
    sig, F, ident = crlb(
        session, model, x, sigma_arcsec=noise, priors=priors,
        undetermined_sigma_arcsec=undetermined_sigma_arcsec,
    )  # fmt: skip
    heads = sorted({round(float(p["heading_deg"]) % 360.0, 1) for p in truth.get("passes", [])})
    summary = {
        "scenario": sc.name,
        "n_sightings": session.n,
        "duration_s": float(session.t_s[-1] - session.t_s[0]) if session.n else 0.0,
        "headings_deg": heads,
        "n_passes": len(truth.get("passes", [])),
        "sigma_arcsec": noise,
        "elevation_range_deg": [
            float(np.degrees(session.ref_el.min())),
            float(np.degrees(session.ref_el.max())),
        ],
        "priors": {k: {"value": v, "sigma": s} for k, (v, s) in (priors or {}).items()},
    }
    res = PlanResult(model, sig, F, ident, summary)
    if consider:
        res.consider = dict(consider)
        res.sigma_consider_arcsec = consider_sigmas(
            session, model, x, F, noise, consider, ident["undetermined"]
        )
    return res


# --------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------
def _field_value(name: str, value: Any, where: str) -> Any:
    """A Scenario setting from text (command line) or a parsed file value, by its type."""

    kinds = {f.name: str(f.type) for f in dataclasses.fields(Scenario)}
    if name not in kinds or name == "name":
        raise InputError(
            f"{where}: unknown setting {name!r}; use one of {' '.join(k for k in kinds)}"
        )
    kind = kinds[name]
    try:
        if kind.startswith("tuple["):
            items = value.split(",") if isinstance(value, str) else list(value)
            conv = float if "float" in kind else str
            return tuple(conv(str(v).strip()) for v in items if str(v).strip())
        if kind.startswith("dict"):
            if isinstance(value, str):
                raise ValueError(value)
            return {str(k): float(v) for k, v in dict(value).items()}
        if kind == "bool":
            if isinstance(value, bool):
                return value
            if str(value).lower() in ("1", "true", "yes", "on"):
                return True
            if str(value).lower() in ("0", "false", "no", "off"):
                return False
            raise ValueError(value)
        if "None" in kind and (value is None or str(value).lower() in ("none", "")):
            return None
        if kind == "int":
            return int(value)
        if kind.startswith("float"):
            return float(value)
        return str(value)
    except (TypeError, ValueError):
        raise InputError(f"{where}: {name} = {value!r}: give {kind_text(kind)}") from None


def _read_plan_file(path: str) -> dict[str, Any]:

    check_input_file(path, "plan file")
    try:
        with open(path, "rb") as f:
            raw = f.read()
    except OSError as err:
        raise InputError(f"{path}: cannot read the plan file ({err.strerror})") from None
    try:
        if path.lower().endswith(".toml"):
            return tomllib.loads(raw.decode("utf-8"))
        return json.loads(raw.decode("utf-8"))
    except (tomllib.TOMLDecodeError, json.JSONDecodeError, UnicodeDecodeError) as err:
        raise InputError(f"{path}: not a valid TOML/JSON plan file ({err})") from None


def _priors_from(items: Any, where: str) -> dict[str, tuple[float, float]]:

    out: dict[str, tuple[float, float]] = {}
    if isinstance(items, dict):
        for name, val in items.items():
            if isinstance(val, str):
                nm, v, s = parse_prior(f"{name}={val}")
            else:
                try:
                    v, s = (float(val[0]), float(val[1]))
                except (TypeError, ValueError, IndexError):
                    raise InputError(f"{where}: prior {name}: give [VALUE, SIGMA]") from None
                nm = name
                if not s > 0:
                    raise InputError(f"{where}: prior {name}: SIGMA must be > 0")
            out[nm] = (v, s)
    else:
        for text in items or []:
            nm, v, s = parse_prior(text)
            out[nm] = (v, s)
    return out


def _build(args: argparse.Namespace) -> tuple[str, dict[str, Any], Model | None, dict, float]:
    settings: dict[str, Any] = {}
    priors: dict[str, tuple[float, float]] = {}
    params: list[str] | None = None
    scenario = "cruise"
    undet = 60.0
    if args.file:
        doc = _read_plan_file(args.file)
        scenario = str(doc.pop("scenario", scenario))
        params = doc.pop("params", None)
        priors.update(_priors_from(doc.pop("priors", {}), args.file))
        for key in ("undetermined_sigma_arcsec", "weak_sigma_arcsec"):  # the old name first
            if key in doc:
                undet = check_weak_sigma(doc.pop(key), f"{args.file}: {key}")
        for name, val in doc.items():
            settings[name] = _field_value(name, val, args.file)
    if args.scenario:
        scenario = args.scenario
    named = {
        "n": args.n,
        "rate_hz": args.rate_hz,
        "pass_duration_s": args.pass_s,
        "slew_s": args.slew_s,
        "sigma_arcsec": args.sigma_arcsec,
        "ins_model": args.ins_model,
        "heading_profile": args.heading_profile,
        "heading_deg": args.headings,
        "turn_rate_deg_s": args.turn_rate_deg_s,
        "roll_amp_deg": args.roll_amp_deg,
        "pitch_amp_deg": args.pitch_amp_deg,
        "yaw_amp_deg": args.yaw_amp_deg,
    }
    options = {"pass_duration_s": "--pass-s", "heading_deg": "--headings"}
    for name, val in named.items():
        if val is not None:
            option = options.get(name, "--" + name.replace("_", "-"))
            settings[name] = _field_value(name, val, option)
    if args.headings is not None and args.heading_profile is None:
        n_head = len(settings["heading_deg"])
        settings["heading_profile"] = "steps" if n_head > 1 else "constant"
    if args.directions:
        az, el = [], []
        for item in args.directions.split(","):
            a, sep, e = item.partition(":")
            try:
                if not sep:
                    raise ValueError
                az.append(float(a))
                el.append(float(e))
            except ValueError:
                raise InputError(f"--directions {item!r}: expected AZ:EL in degrees") from None
        settings.update(sky="fixed", ref_az_deg=tuple(az), ref_el_deg=tuple(el))
    for item in args.set or []:
        key, sep, val = item.partition("=")
        if not sep:
            raise InputError(f"--set {item}: expected KEY=VALUE")
        settings[key.strip()] = _field_value(key.strip(), val.strip(), "--set")
    if args.params:
        params = [p.strip() for p in args.params.split(",") if p.strip()]
    priors.update(_priors_from(args.prior or [], "--prior"))
    if args.undetermined_sigma_arcsec is not None:
        undet = args.undetermined_sigma_arcsec
    if args.weak_sigma_arcsec is not None:
        undet = args.weak_sigma_arcsec
    if args.undetermined_sigma_arcsec is not None or args.weak_sigma_arcsec is not None:
        undet = check_weak_sigma(undet)
    model = None
    ins = settings.get("ins_model")
    if params is not None or ins is not None:
        if ins is None:
            ins = sim.PRESETS.get(scenario, {}).get("ins_model", "euler")
        if ins not in frames.DEFAULT_PARAMS:  # --set ins_model=... reaches here unchecked
            raise InputError(
                f"--set ins_model={ins}: not an INS model; use one of "
                f"{', '.join(frames.DEFAULT_PARAMS)}"
            )
        try:
            model = Model(ins, tuple(params) if params else frames.DEFAULT_PARAMS[ins])
        except ValueError as err:
            raise InputError(f"--params: {err}") from None
    return scenario, settings, model, priors, undet


def format_plan(res: PlanResult) -> str:
    """The plan as people read it: predicted sigmas, determined combinations, weak directions."""
    s = res.summary
    lines = [
        f"Planned session: scenario {s['scenario']}, {s['n_sightings']} sightings over "
        f"{s['duration_s'] / 60.0:.1f} min, {s['n_passes']} passes, headings "
        f"{', '.join(f'{h:g}' for h in s['headings_deg'])} deg, elevations "
        f"{s['elevation_range_deg'][0]:.0f}-{s['elevation_range_deg'][1]:.0f} deg, "
        f"noise {s['sigma_arcsec']:g} arcsec",
        f"Model: {res.model.ins_model} INS, {res.model.k} parameters"
        + (f"; priors on {', '.join(s['priors'])}" if s["priors"] else ""),
        "",
        f"{'parameter':<12}{'predicted sigma (arcsec)':>26}"
        + (f"{'with the walks':>16}" if res.consider else ""),
    ]
    status = res.identifiability.get("status", {})
    for name, sig in res.sigma_arcsec.items():
        text = "undetermined" if sig is None else f"{sig:.3g}"
        flag = "  weak" if status.get(name) == "weak" else ""
        unit = f" {frames.PARAM_UNITS[name]}" if name in frames.PARAM_UNITS else ""  # ms
        text += unit
        if res.consider:
            c = (res.sigma_consider_arcsec or {}).get(name)
            text += f"{('-' if c is None else f'{c:.3g}') + unit:>16}"
        lines.append(f"{name:<12}{text:>26}{flag}" if not res.consider else
                     f"{name:<12}{text:>42}{flag}")  # fmt: skip
    if res.consider:
        walks = ", ".join(f"{n} {q:g}" for n, q in res.consider.items())
        lines.append(
            f"(with the walks: the sigma of the constant fit when {walks} arcsec/sqrt(s) "
            "drift over the session unmodelled: its consider covariance)"
        )
    if "weak" in status.values():
        thr = res.identifiability.get("weak_sigma_arcsec")
        lines.append(f"(weak: determined, but the sigma exceeds {thr:g} arcsec)")
    ident = res.identifiability
    cond = ident["condition_number"]
    lines.append("")
    lines.append(
        "condition number (normalized information): "
        + ("infinite (singular)" if cond is None else f"{cond:.3g}")
    )
    if ident["determined_combinations"]:
        lines.append("determined combinations:")
        for c in ident["determined_combinations"]:
            lines.append(f"  {c['expression']}  +- {c['sigma_arcsec']:.3g} arcsec")
    if ident["notes"]:
        lines.append("notes:")
        lines.extend(f"  - {n}" for n in ident["notes"])
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None, prog: str = "python -m inscal_fg.plan") -> int:
    """``python -m inscal_fg.plan``: print the predicted sigmas of a planned session."""
    p = argparse.ArgumentParser(
        prog=prog,
        description=(
            "Predict the achievable sigma (Cramer-Rao bound) of every calibration parameter for a "
            "planned session, and the combinations it cannot separate, without any readings."
        ),
    )
    p.add_argument("--file", help="plan file (.toml or .json) of scenario settings")
    p.add_argument("--scenario", help="simulator preset to start from (default cruise)")
    p.add_argument("--n", type=int, help="number of sightings")
    p.add_argument("--duration-s", type=float, help="planned duration (s), instead of --n")
    p.add_argument("--rate-hz", type=float, help="sightings per second during a pass")
    p.add_argument("--pass-s", type=float, help="duration of one star pass (s)")
    p.add_argument("--slew-s", type=float, help="time between passes (s)")
    p.add_argument("--sigma-arcsec", type=float, help="noise per sky component (arcsec)")
    p.add_argument("--ins-model", choices=("euler", "level"))
    p.add_argument("--params", help="comma-separated parameters to estimate")
    p.add_argument("--headings", help="ship headings (deg), comma-separated, one per group")
    p.add_argument("--heading-profile", choices=("constant", "turn", "steps"))
    p.add_argument("--turn-rate-deg-s", type=float)
    p.add_argument("--roll-amp-deg", help="roll amplitudes (deg), comma-separated; 0: none")
    p.add_argument("--pitch-amp-deg", help="pitch amplitudes (deg), comma-separated; 0: none")
    p.add_argument("--yaw-amp-deg", type=float)
    p.add_argument("--directions", help="fixed reference directions AZ:EL,... (deg)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="any Scenario setting")
    p.add_argument("--prior", action="append", metavar="NAME=VALUE+-SIGMA", help="arcsec")
    p.add_argument(
        "--weak-sigma-arcsec",
        type=float,
        help="a determined parameter with a larger predicted sigma is flagged weak (default 60)",
    )
    p.add_argument(
        "--undetermined-sigma-arcsec", type=float, help="the old name of --weak-sigma-arcsec"
    )
    p.add_argument("--seed", type=int, default=0, help="picks the catalogue stars")
    p.add_argument(
        "--consider",
        metavar="NAME=Q,...",
        help="also the sigmas when these INS terms or tilts drift as random walks of the stated "
        "intensities (arcsec/sqrt(s), the INS's specification) that the fit does not model "
        "(compare --consider's consider covariance; docs/sigmas_under_drift.md)",
    )
    p.add_argument(
        "--ship",
        metavar="PRESET",
        help="several instruments and nights (two-instruments, two-nights): the predicted "
        "sigmas with 1..I instruments and 1..M nights side by side (docs/joint.md); takes "
        "--n (per instrument and night), --sigma-arcsec, --params, --prior, --json",
    )
    p.add_argument(
        "--json", help="also write the plan as JSON to this file ('-': standard output, no table)"
    )

    return run(p, _main, argv)


def _main(args: argparse.Namespace) -> int:

    check_paths({"--json": args.json})
    with human_text_off(stdout_taken({"--json": args.json})):  # '-': the JSON alone on stdout
        return _plan(args)


def _plan(args: argparse.Namespace) -> int:

    protect(args.file)
    if args.ship:
        return _main_ship(args)
    scenario, settings, model, priors, undet = _build(args)
    consider = None
    if args.consider is not None:
        from .command import parse_consider

        consider = parse_consider(args.consider)
        if not isinstance(consider, dict):
            raise InputError(
                f"--consider {args.consider}: a plan has no data to find walks in; give the "
                "stated intensities NAME=Q[,NAME=Q...] (arcsec/sqrt(s))"
            )
    res = plan(
        scenario, model=model, priors=priors, undetermined_sigma_arcsec=undet,
        seed=args.seed, duration_s=args.duration_s, consider=consider, **settings,
    )  # fmt: skip
    if args.json:
        write_json(args.json, res.to_json())
    print(format_plan(res))
    return 0


def _main_ship(args: argparse.Namespace) -> int:
    """``--ship PRESET``: :func:`inscal_fg.joint.plan_ship` and its comparison table."""

    taken = {"ship", "n", "sigma_arcsec", "params", "prior", "json", "seed", "ins_model"}
    taken |= {"weak_sigma_arcsec"}
    for name, value in vars(args).items():
        if name not in taken and value not in (None, [], False):
            raise InputError(f"--{name.replace('_', '-')}: not taken with --ship; drop it")
    overrides: dict[str, Any] = {}
    if args.n is not None:
        overrides["n"] = args.n
    if args.sigma_arcsec is not None:
        overrides["sigma_arcsec"] = args.sigma_arcsec
    model = None
    if args.params:
        try:
            model = Model(
                args.ins_model or "level",
                tuple(p.strip() for p in args.params.split(",") if p.strip()),
            )
        except ValueError as err:
            raise InputError(f"--params: {err}") from None
    res = plan_ship(
        args.ship,
        model=model,
        seed=args.seed,
        priors=parse_priors(args.prior or []),
        weak_sigma_arcsec=args.weak_sigma_arcsec or 60.0,
        **overrides,
    )
    if args.json:
        write_json(args.json, res.to_json())
    print(format_ship_plan(res), end="")
    return 0


if __name__ == "__main__":
    from ..plumbing.allocator import tune_for_command

    tune_for_command()  # the command line's allocator settings (docs/compare.md)
    sys.exit(main())
