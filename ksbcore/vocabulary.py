"""The words of the chain, spelled once: correction stages and correction methods.

Stages
    The corrections are cumulative (paper section "Overview of the Method"):
    ``d`` camera distortion, then ``a`` PSF anisotropy, then ``i`` isotropic
    PSF.  One :class:`Stage` per state of a galaxy's moments, with every
    spelling the project uses:

    ============  ===========  =========  ========  ===========
    member        ``label``    ``title``  ``key``   ``suffix``
    ============  ===========  =========  ========  ===========
    ``RAW``       ``""``       ``raw``    ``raw``   ``""``
    ``D``         ``d``        ``d``      ``d``     ``_d``
    ``DA``        ``d,a``      ``d,a``    ``da``    ``_da``
    ``DAI``       ``d,a,i``    ``d,a,i``  ``dai``   ``_dai``
    ============  ===========  =========  ========  ===========

    ``label`` is the ``corrections`` column of tab:stats (``stats.ecsv``),
    ``title`` the name shown to a user, ``key`` the key of
    :func:`ksbcore.correct.correct_stages`, ``suffix`` that of the ``e1, e2``
    (and ``e1r, e2r``) columns holding the stage in the pipeline's tables.

Methods
    :class:`Method` names the correction strategies of
    :mod:`ksbcore.strategies` (``params.method``).  ``improved`` and ``paper``
    are the moment-based chains (:data:`MOMENT_METHODS`): they differ in the
    star-weight inversion (:func:`ksbcore.psf.psf_moments`), the 4th-order
    camera correction (:mod:`ksbcore.distortion`) and the isotropic
    correction (:mod:`ksbcore.correct`).  A new strategy adds a member here
    and registers itself in :mod:`ksbcore.strategies`.
"""

import enum

__all__ = ["moment_chain", "Stage", "Method", "MOMENT_METHODS", "STAGE_SUFFIX", "GALAXY_STAGES", "STAR_STAGES"]


class Stage(enum.Enum):
    """A correction stage (module docstring: its spellings)."""

    RAW = ""
    D = "d"
    DA = "da"
    DAI = "dai"

    @property
    def letters(self):
        """The corrections applied, in order (``""``, ``"d"``, ``"da"``, ``"dai"``)."""
        return self.value

    @property
    def label(self):
        """tab:stats ``corrections``: ``""``, ``"d"``, ``"d,a"``, ``"d,a,i"``."""
        return ",".join(self.value)

    @property
    def title(self):
        """Shown to a user: ``"raw"``, ``"d"``, ``"d,a"``, ``"d,a,i"``."""
        return self.label or "raw"

    @property
    def key(self):
        """Key of :func:`ksbcore.correct.correct_stages`: ``"raw"``, ``"d"``, ``"da"``, ``"dai"``."""
        return self.value or "raw"

    @property
    def suffix(self):
        """Suffix of the stage's ``e1, e2`` columns: ``""``, ``"_d"``, ``"_da"``, ``"_dai"``."""
        return f"_{self.value}" if self.value else ""

    @classmethod
    def parse(cls, text):
        """The stage of any of its spellings (a :class:`Stage` is returned as is).

        >>> Stage.parse("d,a") is Stage.parse("da") is Stage.DA
        True
        """
        if isinstance(text, cls):
            return text
        for stage in cls:
            if text in (stage.label, stage.title, stage.key, stage.letters):
                return stage
        msg = f"unknown correction stage {text!r} (expected one of {', '.join(s.title for s in cls)})"
        raise ValueError(msg)

    @classmethod
    def upto(cls, letters):
        """The stages reached by applying ``letters`` (e.g. ``"da"``), raw first."""
        return [s for s in cls if letters.startswith(s.letters)]


class Method(str, enum.Enum):
    """A correction strategy (:mod:`ksbcore.strategies`); compares equal to its name."""

    IMPROVED = "improved"
    PAPER = "paper"
    EXACT = "exact"

    def __str__(self):
        return self.value


#: The methods of the moment-based engine (:mod:`ksbcore.psf`, :mod:`ksbcore.correct`).
MOMENT_METHODS = (Method.IMPROVED.value, Method.PAPER.value)


def moment_chain(method):
    """The moment-based chain that stands for ``method`` where only a moment
    chain applies (the what-if galaxy, the validity simulation of eq:error_model):
    ``method`` itself for "improved" and "paper", "improved" for a method that
    measures through the PSF's pixels ("exact"), which has no such stages.

    >>> moment_chain("paper"), moment_chain("exact")
    ('paper', 'improved')
    """
    method = str(method)
    return method if method in MOMENT_METHODS else Method.IMPROVED.value
#: Stages kept for every galaxy and for the stars corrected as galaxies.
GALAXY_STAGES = tuple(Stage)
STAR_STAGES = (Stage.RAW, Stage.DA)
#: tab:stats ``corrections`` label -> column suffix (for code that works with labels).
STAGE_SUFFIX = {s.label: s.suffix for s in Stage}
