"""inscal_fg: calibrate a ship's INS and deck theodolite from star sightings.

Conventions (frames, signs, parameter names, units) are in ``docs/conventions.md``.
Radians inside, degrees and arcseconds at the edges.
"""

__version__ = "0.1.0"
