"""From archival WFPC2 exposures to a data set and a shear catalogue (``ksbcore prepare``).

- :mod:`.headers`: the WFPC2 header keywords relied on, their meanings, reading exposures;
- :mod:`.crreject`: combining CR-split exposures with cosmic-ray rejection;
- :mod:`.detect`: sky, noise and ``sep`` detection with the weight rule's area;
- :mod:`.classify`: star/galaxy separation on the stellar locus;
- :mod:`.masks`: saturated stars, bleed columns, spikes, chip edges, vignetting;
- :mod:`.prepare`: the whole step, :func:`prepare`;
- :mod:`.lensing`: the per-galaxy shear catalogue of a run (RA/Dec, gamma, weight).
"""

from .prepare import PrepareOptions, prepare

__all__ = ["prepare", "PrepareOptions"]
