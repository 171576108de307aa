"""The ``ksbcore`` command line.

``ksbcore measure IMAGE CATALOGUE -o OUT``
    Weighted moments (eq:centroid, eq:iij_def, eq:jij_def) of every catalogue
    object on its chip, measured as ``ksbcore run`` measures a field (sky
    subtracted, pixel noise estimated: :func:`ksbcore.measure.measure_field`);
    writes one row per input object, in input order.
``ksbcore run [--data DIR] --out DIR [--params FILE.toml] [--param NAME=VALUE ...] [--NAME VALUE ...]``
    The whole RRG chain on a data set (the shipped sample data by default),
    with any parameter of :class:`ksbcore.params.Params` (later sources win:
    the file, then ``--param``, then ``--NAME``); ``--scheduler ADDRESS`` or
    ``--workers N`` run the pointings on a dask cluster (:mod:`ksbcore.distributed`).
``ksbcore simulate [--out DIR] [--archival] [--survey --pointings N]``
    Regenerate the simulated WFPC2 sample data (needs the ``sim`` extra);
    ``--archival`` writes the same scenes as archival-format exposures;
    ``--survey`` a survey of N pointings reusing a data set's pixels
    (:mod:`ksbcore.simulate.survey`).
``ksbcore prepare RAW... --out DIR``
    Archival WFPC2 exposures (with their data-quality files) to a data set
    (:mod:`ksbcore.archival`).

Errors reach the user as one line on stderr and exit status 2 (1 for an
internal error, whose traceback ``KSBCORE_DEBUG=1`` shows), never a traceback.
"""

import argparse
import contextlib
import os
import signal
import sys
import threading
import warnings

import numpy as np

from . import __version__
from . import instrument
from . import params as P
from .diagnostics import weight_rule_rrg
from .errors import DataError, KsbcoreError
from .io import check_on_image, read_catalogue, read_chip_images, write_table
from .manifest import dataset_warnings
from .measure import measure_field
from .outputs import check_output_path
from .pipeline import Pipeline, run_to_directory

EXIT_USAGE = 2


def _parser():
    parser = argparse.ArgumentParser(
        prog="ksbcore",
        description="RRG (Rhodes, Refregier & Groth 2000) weak-lensing shape measurement for HST/WFPC2.")
    parser.add_argument("--version", action="version", version=f"ksbcore {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    measure = sub.add_parser("measure", help="weighted moments of catalogue objects",
                             description="Measure centroids and Gaussian-weighted moments to 4th order "
                                         "(eq:centroid, eq:jij_def) of every catalogue object.")
    measure.add_argument("image", help="FITS image (one HDU per chip, or a single chip)")
    measure.add_argument("catalogue", help="FITS or ECSV catalogue with columns x, y (0-based px) and "
                                           "chip for multi-chip images")
    measure.add_argument("-o", "--out", required=True, help="output table (.ecsv or .fits)")
    measure.add_argument("--omega", type=float, default=2.0,
                         help="weight width omega in pixels (default 2.0)")
    measure.add_argument("--omega-from-area", action="store_true",
                         help="use the paper's rule omega = max(OMEGA, sqrt(area/pi)) from the "
                              "catalogue's area column")
    measure.add_argument("--noise", type=float, default=None,
                         help="pixel noise sigma (image units) for e1_err, e2_err (default: each chip's "
                              "robust estimate, as ksbcore run)")
    measure.add_argument("--one-based", action="store_true",
                         help="catalogue positions are 1-based (SExtractor, IRAF, FOCAS): subtract 1")
    measure.add_argument("--overwrite", action="store_true", help="replace an existing output file")

    run = sub.add_parser("run", help="the whole correction chain on a data set",
                         description="Star fields -> PSF model per chip; galaxy fields -> corrected catalogue "
                                     "at every stage; writes stats.ecsv (tab:stats) and shear.ecsv.")
    run.add_argument("--data", default=None, help="data set directory with dataset.toml "
                                                  "(default: the shipped simulated sample data)")
    run.add_argument("--out", required=True, help="output directory")
    run.add_argument("--overwrite", action="store_true",
                     help="replace a previous ksbcore run result in --out (never other files)")
    run.add_argument("--quiet", action="store_true", help="no progress messages")
    cluster = run.add_mutually_exclusive_group()
    cluster.add_argument("--scheduler", metavar="ADDRESS", default=None,
                         help="send the per-pointing work to a running dask.distributed scheduler "
                              "(e.g. tcp://127.0.0.1:8786; needs the distributed extra)")
    cluster.add_argument("--workers", metavar="N", type=int, default=None,
                         help="start a local dask cluster of N worker processes for the per-pointing work")
    _add_parameter_options(run)

    simulate = sub.add_parser("simulate", help="regenerate the simulated WFPC2 sample data",
                              description="Simulate the WFPC2 sample data set with GalSim from published "
                                          "instrument facts (not archival HST data).")
    simulate.add_argument("--out", default=None,
                          help="output directory (default: the shipped sample_data/, which is replaced only "
                               "with --overwrite)")
    simulate.add_argument("--overwrite", action="store_true",
                          help="replace an existing simulated data set at --out (never other files)")
    simulate.add_argument("--seed", type=int, default=None, help="random seed (default: the sample data's seed)")
    simulate.add_argument("--pointings", type=int, default=None,
                          help="number of Survey-Strip-like pointings (default: as shipped; 28 is the full strip)")
    simulate.add_argument("--survey", action="store_true",
                          help="instead of rendering, write a survey of --pointings pointings (default 200) that "
                               "reuse the images, catalogues and star fields of --base (no new pixels; for "
                               "throughput measurements, see ksbcore.simulate.survey); needs --out")
    simulate.add_argument("--base", default=None, help="with --survey: the data set reused (default the sample data)")
    simulate.add_argument("--quiet", action="store_true", help="no progress bar")
    simulate.add_argument("--archival", action="store_true",
                          help="write the scenes as archival-format WFPC2 exposures (CR-split pairs with cosmic "
                               "rays, hot pixels, saturated stars, data-quality files) for `ksbcore prepare`")
    _add_prepare(sub)
    return parser


def _add_prepare(sub):
    prepare = sub.add_parser("prepare", help="archival WFPC2 exposures to a data set",
                             description="Group WFPC2 exposures by target and filter, combine CR-split exposures "
                                         "with cosmic-ray rejection, mask data-quality flags, detect with sep, "
                                         "separate stars from galaxies, mask saturated stars, bleed columns, "
                                         "spikes, edges and the vignetted strip, and write a data set "
                                         "(dataset.toml, images, catalogues) for `ksbcore run`.")
    prepare.add_argument("raw", nargs="+", help="science exposures (*_c0m.fits / *_c0f.fits, multi-extension); "
                                                 "their *_c1m / *_c1f data-quality files are found beside them "
                                                 "or may be listed too")
    prepare.add_argument("--out", required=True, help="data set directory to write")
    prepare.add_argument("--no-dq", action="store_true",
                         help="go on when a data-quality file is missing (bad pixels unmasked; objects flagged)")
    prepare.add_argument("--stars", action="append", default=[], metavar="FIELD",
                         help="treat FIELD (its TARGNAME) as a star field for the PSF model (default: decided "
                              "from its detections); repeatable")
    prepare.add_argument("--galaxies", action="append", default=[], metavar="FIELD",
                         help="treat FIELD as a galaxy field; repeatable")
    prepare.add_argument("--truth", default=None, help="input-shear table of simulated exposures to record in "
                                                       "the manifest (pointing, chip, gamma1_true, gamma2_true)")
    prepare.add_argument("--mag-limit", type=float, default=26.0,
                         help="galaxies fainter than this (header zero point) are flagged FAINT and left out "
                              "(default 26, the paper's I < 26)")
    prepare.add_argument("--overwrite", action="store_true", help="replace an existing data set in --out")


def _measure(args):
    """The field measurement of ``ksbcore run`` (:func:`ksbcore.measure.measure_field`:
    sky subtracted, noise estimated) with the pipeline's weight rule."""
    if args.noise is not None and not (np.isfinite(args.noise) and args.noise >= 0):
        raise DataError(f"--noise {args.noise}: must be a finite pixel noise sigma >= 0")
    if not (np.isfinite(args.omega) and args.omega > 0):
        raise DataError(f"--omega {args.omega}: must be a positive finite width in pixels")
    inputs = (args.image, args.catalogue)
    check_output_path(args.out, inputs=inputs, overwrite=args.overwrite)  # before any work
    images = read_chip_images(args.image)
    catalogue = read_catalogue(args.catalogue, one_based=args.one_based)
    check_on_image(catalogue, images, args.catalogue)
    if "chip" not in catalogue.colnames:
        catalogue["chip"] = np.full(len(catalogue), next(iter(images)))
    if args.omega_from_area:
        if "area" not in catalogue.colnames:
            raise DataError(f"{args.catalogue}: --omega-from-area needs an area column")
        omega = weight_rule_rrg(catalogue["area"], args.omega)  # a missing area gets --omega
    else:
        omega = np.full(len(catalogue), args.omega)
    result = measure_field(images, catalogue, omega, args.catalogue, noise=args.noise)
    result = result[["chip", *(c for c in result.colnames if c != "chip")]]
    write_table(result, args.out, inputs=inputs, overwrite=args.overwrite)
    print(f"measured {len(result)} objects, {int(np.sum(result['flags'] != 0))} flagged -> {args.out}")


def _add_parameter_options(command):
    """``--params FILE``, ``--param NAME=VALUE`` and one ``--NAME VALUE`` per
    parameter, generated from the parameters' metadata (:func:`ksbcore.params.specs`)."""
    command.add_argument("--params", metavar="FILE", default=None,
                         help="TOML file of parameters: NAME = VALUE, flat or in [group] tables "
                              f"({', '.join(P.GROUPS)})")
    command.add_argument("--param", metavar="NAME=VALUE", action="append", default=[],
                         help="set one parameter (repeatable); tuples comma-separated, e.g. chips=2,3")
    defaults = P.Params()
    for title_key, title in P.GROUPS.items():
        group = command.add_argument_group(f"parameters: {title.lower()}")
        for name, spec in P.specs().items():
            if spec.group != title_key:
                continue
            default = getattr(defaults, name)
            shown = ",".join(map(str, default)) if isinstance(default, tuple) else default
            allowed = spec.allowed()
            choices = f" ({', '.join(map(str, allowed))})" if allowed else ""
            unit = f", {spec.unit}" if spec.unit else ""
            help_text = f"{spec.help}{choices} [{spec.label}{unit}; default {shown}]".replace("%", "%%")
            group.add_argument("--" + name.replace("_", "-"), dest=f"param_{name}", metavar="VALUE", default=None,
                               help=help_text)


def _params_from_args(args):
    """The :class:`ksbcore.params.Params` of ``--params``, ``--param`` and ``--NAME`` (in that order)."""
    values = P.read_params_file(args.params) if args.params else {}
    params = P.from_mapping(values)
    changes = {}
    for item in args.param:
        name, sep, text = item.partition("=")
        if not sep:
            raise DataError(f"--param {item!r}: expected NAME=VALUE")
        changes[name.strip()] = P.parse_value(name.strip(), text.strip())
    for name in P.specs():
        text = getattr(args, f"param_{name}")
        if text is not None:
            changes[name] = P.parse_value(name, text)
    return P.from_mapping(changes, base=params)


def _run(args):
    params = _params_from_args(args)
    progress = None if args.quiet else (lambda message: print(message, file=sys.stderr))
    dataset = Pipeline(args.data).dataset  # reads the manifest only
    for line in dataset_warnings(dataset):
        print(f"ksbcore run: warning: {line}", file=sys.stderr)
    with contextlib.ExitStack() as stack:
        pointing_map = None
        if args.scheduler is not None or args.workers is not None:
            from .distributed import PointingMapper, connect  # deferred: dask is the optional distributed extra

            client = stack.enter_context(connect(args.scheduler, args.workers, say=progress or (lambda m: None)))
            pointing_map = PointingMapper(client, progress=False if args.quiet else None)
        result = run_to_directory(dataset, args.out, params=params, progress=progress, overwrite=args.overwrite,
                                  pointing_map=pointing_map)
    print(f"wrote corrected catalogue, PSF model, stats.ecsv and shear.ecsv to {args.out} "
          f"({len(result.galaxies)} galaxies)")
    for line in _summary(result):
        print(line)


def _summary(result):
    """A few lines a user checks first: the stars behind the PSF model and,
    with a truth table, the recovered shear against the input."""
    lines = []
    for field, stars in result.stars.items():
        chips = np.asarray(stars["chip"])
        selected = np.asarray(stars["selected"], bool)
        camera = instrument.get(result.meta.get("instrument", "WFPC2"))
        per_chip = ", ".join(f"{camera.chip_name(c)}: {int(np.sum(selected & (chips == c)))}"
                             for c in result.params.chips)
        lines.append(f"  stars {field}: {int(selected.sum())} of {len(stars)} selected ({per_chip})")
    fit, problem = result.shear.meta.get("truth_fit"), result.shear.meta.get("truth_fit_error")
    if fit is not None:
        lines.append(f"  shear against the input ({fit['n']} chips): chi2 {fit['chi2']:.1f} for {fit['dof']} "
                     f"dof, m = {fit['m']:+.3f} +- {fit['m_err']:.3f}, c = ({fit['c1']:+.4f}, {fit['c2']:+.4f})"
                     f" +- ({fit['c1_err']:.4f}, {fit['c2_err']:.4f})")
    elif problem is not None:
        lines.append(f"  shear against the input: not computed ({problem})")
    return lines


def _simulate(args):
    if args.survey:
        _survey(args)
        return
    try:
        # deferred: the simulator needs the optional sim extra (GalSim, sep)
        from .simulate import make_sample_data
        from .simulate.dataset import default_output_dir
    except ImportError as exc:
        raise KsbcoreError(f"ksbcore simulate needs the sim extra (pip install 'ksbcore[sim]'): {exc}") from None
    if args.archival:
        from .simulate.archival import make_archival_exposures

        if args.out is None:
            raise KsbcoreError("--archival needs --out DIR (the shipped sample data are not archival exposures)")
        kwargs = {key: value for key, value in (("seed", args.seed), ("n_pointings", args.pointings))
                  if value is not None}
        say = None if args.quiet else (lambda message: print(message, file=sys.stderr))
        out = make_archival_exposures(args.out, progress=say, overwrite=args.overwrite, **kwargs)
        print(f"wrote simulated archival-format WFPC2 exposures to {out}/raw (NOT HST data)")
        return
    kwargs = {key: value for key, value in (("seed", args.seed), ("n_pointings", args.pointings))
              if value is not None}
    out = args.out if args.out is not None else default_output_dir()
    out = make_sample_data(out, progress=not args.quiet, overwrite=args.overwrite, **kwargs)
    print(f"wrote the simulated sample data to {out}")


def _survey(args):
    from .simulate.survey import make_survey  # deferred: the simulate package imports GalSim (sim extra)

    if args.out is None:
        raise KsbcoreError("ksbcore simulate --survey: give --out (a new directory)")
    n = 200 if args.pointings is None else args.pointings
    out = make_survey(args.out, n, base=args.base, overwrite=args.overwrite)
    print(f"wrote a survey of {n} pointings (reusing {args.base or 'the sample data'}) to {out}")


def _prepare(args):
    from .archival import PrepareOptions, prepare  # deferred: ksbcore prepare needs the optional sep

    options = PrepareOptions(allow_missing_dq=args.no_dq, star_fields=tuple(args.stars),
                             galaxy_fields=tuple(args.galaxies), truth=args.truth, overwrite=args.overwrite,
                             mag_limit=args.mag_limit)
    prepare(args.raw, args.out, options)


COMMANDS = {"measure": _measure, "run": _run, "simulate": _simulate, "prepare": _prepare}


class _Terminated(KeyboardInterrupt):
    """SIGTERM, handled as SIGINT is: outputs in progress are discarded."""

    def __init__(self, signum):
        super().__init__(signum)
        self.signum = signum


def _raise_terminated(signum, frame):
    raise _Terminated(signum)


def main(argv=None):
    """Entry point of the ``ksbcore`` console script; returns the exit status."""
    args = _parser().parse_args(argv)
    previous = None
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        with warnings.catch_warnings():
            warnings.showwarning = _one_line_warning(args.command)
            return _dispatch(args)
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def _one_line_warning(command):
    """Warnings from ksbcore or the libraries under it, one line each (no source
    line, no file path of the library)."""
    def show(message, category, filename, lineno, file=None, line=None):
        text = " ".join(str(message).split())
        print(f"ksbcore {command}: warning: {category.__name__}: {text}", file=file or sys.stderr)
    return show


def _dispatch(args):
    try:
        COMMANDS[args.command](args)
    except KsbcoreError as exc:
        print(f"ksbcore {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except (OSError, MemoryError) as exc:
        print(f"ksbcore {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt as exc:
        signum = getattr(exc, "signum", signal.SIGINT)
        print(f"ksbcore {args.command}: interrupted ({signal.Signals(signum).name}); "
              "nothing was written in place", file=sys.stderr)
        return 128 + int(signum)
    except Exception as exc:  # a bug: still one line for the user, the traceback on request
        if os.environ.get("KSBCORE_DEBUG"):
            raise
        print(f"ksbcore {args.command}: internal error: {type(exc).__name__}: {exc} "
              "(set KSBCORE_DEBUG=1 for the traceback, and please report it)", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
