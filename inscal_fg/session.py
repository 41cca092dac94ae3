"""Session files: one row per sighting (columns in ``docs/conventions.md``).

A :class:`Session` holds the validated sightings in radians. Row numbers refer to the file as
a person sees it in an editor: the header is line 1, the first sighting is row 2.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pandas as pd


@dataclass
class Session:
    """Validated sightings, radians inside.

    Attributes (arrays of shape (N,)):
      ``row``: the file row of each sighting (header = 1), used in every report;
      ``t_s``: time in seconds (given ``t_s``, else seconds since the first ``utc``);
      ``utc``: datetime64[ns] or None; ``theo_az, theo_el``: the theodolite reading;
      ``roll, pitch, heading``: the INS-reported attitude; ``ref_az, ref_el``: the true
      local-level direction (given, or computed from the star); ``sigma_az, sigma_el``: the
      per-sighting noise of the azimuth and elevation readings (rad; azimuth as an angle, its
      sky sigma is ``sigma_az cos(el)``) or None; ``pass_id``: star pass label or None;
      ``star``: star names or None; ``extra``: the carried-through columns.
    """

    path: str | None
    row: np.ndarray
    t_s: np.ndarray
    theo_az: np.ndarray
    theo_el: np.ndarray
    roll: np.ndarray
    pitch: np.ndarray
    heading: np.ndarray
    ref_az: np.ndarray
    ref_el: np.ndarray
    utc: np.ndarray | None = None
    sigma_az: np.ndarray | None = None
    sigma_el: np.ndarray | None = None
    pass_id: np.ndarray | None = None
    star: np.ndarray | None = None
    extra: pd.DataFrame | None = None
    warnings: list[str] = field(default_factory=list)
    source_format: str = "csv"

    @property
    def n(self) -> int:
        return int(self.row.shape[0])

    def subset(self, mask: np.ndarray) -> Session:
        """The sightings selected by a boolean mask or index array (same path, warnings)."""

        def pick(a):
            return None if a is None else a[mask]

        return Session(
            path=self.path,
            row=self.row[mask],
            t_s=self.t_s[mask],
            theo_az=self.theo_az[mask],
            theo_el=self.theo_el[mask],
            roll=self.roll[mask],
            pitch=self.pitch[mask],
            heading=self.heading[mask],
            ref_az=self.ref_az[mask],
            ref_el=self.ref_el[mask],
            utc=pick(self.utc),
            sigma_az=pick(self.sigma_az),
            sigma_el=pick(self.sigma_el),
            pass_id=pick(self.pass_id),
            star=pick(self.star),
            extra=None if self.extra is None else self.extra.iloc[np.arange(self.n)[mask]],
            warnings=list(self.warnings),
            source_format=self.source_format,
        )
