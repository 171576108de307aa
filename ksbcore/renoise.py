"""The pixel-noise bias by re-noising and extrapolation to zero noise (``noise_bias="renoise"``).

Why
    The second-order series of :mod:`ksbcore.noise_bias` is an expansion in
    the relative noise of the deconvolved moments.  For galaxies not much
    larger than the PSF the deconvolution raises that noise (21% on the
    size ``T = S_20 + S_02`` at a Gaussian sigma of 1 px through a 1 px PSF)
    and the series converges too slowly: the second-order term over-predicts
    the bias of ``<e>`` and of ``G`` (module docstring there).  Re-noising
    measures the dependence of the estimator on the noise variance on the
    data themselves, to every order at once, and needs no model of the
    galaxies and no simulation: only the pixel variance the pipeline already
    has (``variance``).

Derivation
    Let ``d = t + n`` be the pixels, ``t`` the noiseless image, ``n`` Gaussian
    with the known variance ``sigma^2`` per pixel (a map or a number), and
    ``F(d)`` one of the estimator's per-galaxy terms: ``e1, e2``
    (eq:epsilon_def, the deconvolved weighted moments of :mod:`ksbcore.exact`
    taken about the centroid of eq:centroid) or the term of the shear
    susceptibility ``G_i = 2 - e^2 - lambda/2 - e . mu / 2``
    (eq:epsilon_gamma), whose means give ``gamma = <e> / G``
    (eq:gamma_epsilon).  Write ``mu(s) = E[F(t + n_s)]`` for noise of
    variance ``s sigma^2``.  Expanding ``F`` about ``t`` and averaging over
    Gaussian noise keeps only even orders, the ``2k``-th of which is
    proportional to ``sigma^(2k) s^k``:

    .. math::
        \\mu(s) = F(t) + a_1 s + a_2 s^2 + a_3 s^3 + \\dots

    (``a_1`` is the second-order bias of :mod:`ksbcore.noise_bias`).  A copy
    ``d_k = d + sqrt(k) n'`` with ``n'`` independent of ``n`` and of the same
    variance has Gaussian noise of variance ``(1 + k) sigma^2``, so
    ``E[F(d_k)] = mu(1 + k)`` *exactly*: the copies sample the curve
    ``mu(s)`` at ``s_j = 1, 1 + k_1, 1 + k_2`` (:data:`RENOISE_STEPS`).  The
    polynomial through those points, evaluated at ``s = 0``, is

    .. math::
        \\hat F = \\sum_j w_j F(d_{k_j}),\\qquad
        w_j = \\prod_{l \\ne j} \\frac{s_l}{s_l - s_j},\\qquad \\sum_j w_j = 1,

    with ``E[F^] = F(t) + a_3 s_1 s_2 s_3 + O(a_4)``: the first two orders
    of the bias are removed whatever their size, and what is left is the
    third, ``1.875`` times its value in the data for ``s = 1, 1.25, 1.5``
    (``sum_j w_j s_j^3 = prod_j s_j``; the weights are 15, -24, 10).  Because
    the weights sum to one, ``F^ - F(d) = sum_j w_j (F(d_k_j) - F(d))``: the
    galaxy's intrinsic shape cancels, and the per-galaxy bias written to
    ``e1_noise_bias, e2_noise_bias, G_noise_bias`` is ``F(d) - F^``
    (subtracted by :func:`ksbcore.shear.shear` as for ``"second_order"``).

    Each copy is measured twice, with ``+sqrt(k) n'`` and ``-sqrt(k) n'``,
    and the two averaged: that cancels every term odd in ``n'``, so the
    added noise enters ``F^`` only through its even terms (their mean is the
    signal, their scatter is of second order) and the large weights cost
    little: on the closed-form Gaussians (tests/test_noise_bias.py) the
    per-galaxy scatter of ``F^`` is that of ``F(d)`` to 1%.  Why small steps
    (``s <= 1.5``): the curve ``mu(s)`` of a small galaxy is far from a
    polynomial at large ``s`` (the deconvolved ``T`` nears zero, where
    ``1/T`` has a heavy tail): with ``s = 1, 2, 3`` the extrapolation of
    those Gaussians at sigma 1 px diverged (``G`` scattered by 200 per
    galaxy), with ``1, 1.25, 1.5`` it is as noisy as the data.

    The centroid is refitted on every copy (from the same starting
    positions), so its noise is in ``F`` as in the data.  The random numbers
    come from ``numpy.random.default_rng(seed)``; the pipeline's seed is
    ``(RENOISE_SEED, chip)``, recorded in ``shear.ecsv``'s ``meta``.

Where a copy is flagged
    A copy flagged at its higher noise (e.g. ``NOT_POSITIVE_DEFINITE``: the
    deconvolved ``T`` of a small galaxy near zero) is a galaxy at the edge of
    the regime where ``mu(s)`` is smooth: its terms there have a heavy tail
    (``|e| > 1``, ``G_i`` of order 100), and one such copy weighted 24 ruins
    the sample's mean.  Measured on PSF A's small exp galaxies (S/N 20, 6
    pairs, the 369 of 384 galaxies never flagged in the data), keeping the
    flagged copies' values left ``G`` +7% +- 7%; rejecting the galaxies with
    a flagged copy instead selects them by their noise (on the 1 px
    Gaussians: 5.7% of them, ``<e>`` moved by -3.4%).  So where a copy is
    flagged (or its terms are not finite) :func:`ksbcore.measure_deconvolved`
    keeps the second-order series of :mod:`ksbcore.noise_bias` for that
    galaxy (``renoise_bias`` returns NaN there): on those small galaxies
    ``G``'s bias went from +3.0% (uncorrected) and -0.72% +- 0.12%
    (second order) to -0.11% +- 0.28%, the slope of ``<e>`` from +2.0% and
    -0.8% to +0.3% and -0.1% (+- 0.2%, 0.6%).

On the benchmark grid
    ``python validation/grid_summary.py --runs rn`` (``shear_recovery.py
    --psfs P --methods built --noise 20 --pairs 16 --noise-bias --renoise
    --common-noise --out-suffix rnP``, ``results/shear_recovery_rn.ecsv``;
    PSFs A-F; the mean over PSFs, profiles and components, its error from
    the pairs' scatter), ``m(S/N 20) - m(noiseless)``:

    * small galaxies (d' 1.17-1.27): -2.89% (none), -2.09% (second order),
      -1.56% (renoise), +- 0.12%; per PSF, profile and component the
      renoise values run from -0.29% to -2.92% (+- 0.3% to 0.9%): the goal
      of 1% is not met (below: why);
    * large galaxies: -1.29%, -0.01%, +0.08% (+- 0.03%), each within
      -0.14% .. +0.40% (+- 0.06% to 0.23%): met.

    The error cost: the pairs' rms scatter of ``m`` with renoise is 0.58%
    (small) and 0.13% (large), against 0.58% and 0.10% uncorrected and
    0.50% and 0.09% with the second-order series: 1.15 and 1.4 times the
    latter's.

What it does not include, and what limits the small galaxies
    The flags of the noisy data themselves (a selection of galaxies by
    their noisy values: not measured, they cannot be re-noised), the noise
    of the PSF model.  Cost: four more measurements of each galaxy (five in
    all) and the second-order series.

    The selection is what is left for galaxies not much larger than the PSF.
    On PSF A's small galaxies at S/N 20 (``python validation/noise_bias.py
    --psf A --bin small --pairs 12 --noise-bias --renoise --common-noise``,
    ``results/noise_bias_A_small_corrected_renoise.ecsv``; m1, m2, errors
    0.4%-0.9%), ``m(S/N 20) - m(noiseless)``:

    ======================  =============  =============
    variant                 exp (d' 1.27)  deV (d' 1.17)
    ======================  =============  =============
    none                    -2.9%, -2.3%   -4.2%, -4.3%
    second order            -2.0%, -1.5%   -3.1%, -2.8%
    renoise                 -1.7%, -1.3%   -2.8%, -2.3%
    renoise: G alone        +0.16%, +0.17% -1.0%, -1.0%
    renoise: e alone        -1.5%, -1.2%   -1.2%, -1.2%
    ======================  =============  =============

    (second order: ``G`` alone +0.8%, +1.0%; ``e`` alone -2.0% to -3.6%).
    The galaxies the data never flag are corrected: on the 369 of PSF A's
    384 small exp galaxies unflagged in all of 12 realisations (6 pairs),
    the bias goes from -0.9%, -1.0% (+- 0.5%, 0.4%) to -0.04%, -0.16%
    (second order; +- 0.3%) and +0.39%, -0.02% (renoise; +- 0.4%, 0.5%),
    ``G``'s part from +3.0% to -0.72% and -0.11%.  The 15 flagged in some
    realisations carry the rest: with each realisation's own unflagged
    galaxies (the shear's sample) the same pairs give -2.0%, -2.0% (none),
    -1.2%, -1.1% (second order), -0.5%, -0.9% (renoise; +- 0.5% to 0.9%),
    and the flagged rows themselves -0.4% to -0.6% more (``total`` against
    ``common`` there).  A galaxy near the flag's threshold (the deconvolved
    quadrupole not positive definite) is kept in the realisations where the
    noise moved it away from it: the mean of its kept ``e`` is not the
    unconditional mean that either correction estimates.

A selection-aware version at the sample level (measured; not used)
    The copies' own flags make the selection re-noisable too.  With ``K_i``
    a galaxy's kept indicator (1 if unflagged, else 0), the sample's sums
    ``sum_i K_i``, ``sum_i K_i e_i``, ``sum_i K_i G_i`` are linear in the
    per-galaxy terms ``K F``, and ``E[K F (d_k)] = E[K F](1 + k)`` exactly,
    flags and all: so the per-galaxy extrapolation of ``K``, ``K e`` and
    ``K G_i`` (the copies' terms zero where a copy is flagged, a galaxy
    flagged in the data entering through its copies) gives the sums at zero
    noise, selection included, and ``gamma = sum (K e)^ / sum (K G)^``
    (eq:gamma_epsilon, the common ``N`` cancelled).  Where no copy of any
    galaxy is flagged it is the per-galaxy ``renoise`` exactly (PSF A's large
    exp galaxies, 8 pairs: +0.14%, +0.05% +- 0.24% both); where only copies
    are flagged (PSF A's large deV galaxies) it is +22%, -4% +- 13%, 5%
    against renoise's +0.6%, +0.6% +- 0.4%.  Measured with
    ``python validation/noise_bias.py --psf A --bin small --pairs 32
    --noise-bias --renoise --population --common-noise``
    (``results/noise_bias_A_small_corrected_renoise_population.ecsv``; the
    same realisations and copies as ``renoise``; ``m(S/N 20) -
    m(noiseless)``, m1, m2):

    ===============================  ======================  =======================
    variant (steps ``k``)            exp (d' 1.27)           deV (d' 1.17)
    ===============================  ======================  =======================
    none                             -3.1, -2.8 +- 0.4       -3.4, -3.1 +- 0.5
    renoise (per galaxy)             -1.8, -1.6 +- 0.4       -1.7, -1.2 +- 0.5
    renoise, never flagged galaxies  -0.3, +0.1 +- 0.2       -0.1, -1.0 +- 1.4, 0.8
    population, 0.25, 0.5            -12, -19 +- 11, 8       -33, -1 +- 17, 19
    population, linear 0.25          -0.8, -0.6 +- 2.5, 1.8  +0.9, +5.2 +- 3.2, 3.7
    population, 0.125, 0.25          -29, -42 +- 28, 25      +136, +130 +- 177, 98
    population, 0.25, 0.5, 0.75      +39, -179 +- 85, 113    +311, -163 +- 279, 437
    population, 0.5, 1               -2.5, +5.6 +- 4.2, 3.5  +7.3, -0.3 +- 7.3, 7.5
    population, linear 0.5           +0.7, +2.6 +- 1.5, 1.0  +6.3, +6.0 +- 2.0, 2.2
    population, 1, 2                 +2.2, +1.4 +- 2.5, 1.6  +5.5, +11.6 +- 3.0, 3.5
    population, linear 1             +1.8, +1.7 +- 1.1, 0.8  +5.6, +7.9 +- 1.3, 1.3
    ===============================  ======================  =======================

    (in %; the other steps with ``--steps``, 32 pairs, results
    ``..._population_steps*.ecsv``).  Unbiased in expectation, it costs 24
    to 38 times the per-galaxy renoise's error on the same realisations
    with the default steps, and no choice of steps reaches both: small
    steps amplify the noise (the weights grow as ``1/k^2``), large ones
    leave the small galaxies' curve ``mu(s)``, not a polynomial out to
    ``s = 3``, over-corrected by 2-8%.  Why: over 32 pairs 149 of the 384
    small exp galaxies (195 of 256 deV) are flagged in some realisation or
    copy, 0.4%-0.6% of the data's galaxies and 2.2%-3.4% of the kept ones'
    copies in each realisation: such a galaxy enters or leaves the
    selection between the data and its copies, and the extrapolation
    multiplies that jump by the weights (15 for the data, -12 and 5 for
    each copy): it counts ``K^ ~ +-8 .. 13`` times its ``e`` (intrinsic
    ``|e| ~ 0.3``) instead of 0 or 1, so the shape noise no longer cancels.
    In real data (no rings) it is the same inflation of the shape noise's
    variance, by ``1 + f <(K^ - 1)^2>`` ~ 3-7 (``f`` the fraction of galaxies
    touched).  Half or more of it is the data's own entry or exit (weight
    15): four independent
    draws of the copies' noise per realisation (``--copy-draws 4``, 8 pairs)
    shrink the error only 1.3-2 times, so more copies (or cheaper ones, in
    the moments' space) do not rescue it.  A smooth weight in ``|e|``
    instead of the flags (1 below 0.6, 0 above 0.95: ``W F`` continuous
    across the flag, which is reached only through ``|e| = 1``) changes by
    ``O(1)`` between copies at S/N 20 and is amplified alike (+6%, +23%
    +- 5%, 8%), and weighted so, the uncorrected estimator is worse (-5.5%
    exp, -7% to -8% deV).  Rebuilding the per-galaxy renoise with the
    highest order the kept copies allow (instead of the second-order series
    where a copy is flagged) leaves -2.0%, -1.8% and -2.1%, -1.9%: the
    fallback is not what limits it.  So the selection of the marginal
    galaxies, a discontinuous function of the pixels, cannot be
    extrapolated from ``s >= 1`` to ``s = 0`` at a useful noise.

The selection's response to shear (measured in validation; not in ksbcore yet)
    What does treat it is a response taken at the data's own noise, as
    metacalibration's ``R_S``: under a shear the mean of the selected
    galaxies' ``e`` changes through their ``e`` (``G``, noise-corrected by
    ``renoise``) and through which galaxies are selected, ``R_S = (<e>_S+ -
    <e>_S-) / 2 d``, the mean of the unsheared ``e`` over the galaxies that
    would be kept were each sheared by ``+-d``: kept when ``|e + A d| < 1``
    (positive definite; no other flag, ``T > 0``), ``A`` the shear columns
    of the matrix ``A_ij`` of the paper's section "Measurement of the Shear"
    (``de_i = A_ij gamma_j``, with ``nu``) at each galaxy's noisy moments;
    then ``gamma = <e - b> / (<G_i - b_G> + R_S)``.  No copy, no simulation,
    no fitted factor; zero without noise (no galaxy near ``|e| = 1``).
    ``python validation/noise_bias.py --psf P --bin small --pairs 32
    --noise-bias --renoise --common-noise --out-suffix rs`` for P = A-F,
    then ``python validation/grid_summary.py --runs rs`` (``results/
    noise_bias_rs.ecsv``; the same realisations as ``renoise``), the mean
    over PSFs, profiles and components of ``m(S/N 20) - m(noiseless)`` of
    the small galaxies (24 values), its error, their range and rms error:

    ==========================  ===============  ===============  =====
    PSFs A-F, small galaxies    mean             range            rms
    ==========================  ===============  ===============  =====
    none                        -2.93% +- 0.10%  -3.45 .. -1.86   0.47%
    renoise                     -1.58% +- 0.09%  -2.40 .. -0.26   0.45%
    renoise + R_S, d = 0.03     -0.29% +- 0.10%  -1.08 .. +1.01   0.50%
    renoise + R_S, d = 0.01     +0.09% +- 0.17%  -1.42 .. +1.84   0.83%
    ==========================  ===============  ===============  =====

    The goal of 1% is met by the mean, and by every value within its error
    (the worst -1.08% +- 0.47% and +1.01% +- 0.62%; the exp galaxies keep
    -0.55% +- 0.12% on average, the deV -0.03% +- 0.16%).  On an
    independent scene and noise (``--seed 3000 --out-suffix rs_seed3000``,
    ``grid_summary.py --runs rs --suffix rs_seed3000``) renoise leaves
    -1.27% +- 0.19% and ``R_S`` (``d = 0.03``) -0.10% +- 0.20%, each value
    within its error of 1% (range -1.74% +- 1.14% .. +2.92% +- 3.60%, PSF
    B's exp m1, one heavy-tailed pair in renoise's too: +1.95% +- 3.60%).
    The error grows 1.1 times for ``d = 0.03``
    (1.8 times for ``d = 0.01``, which counts fewer galaxies crossing; at
    ``d = 0.003`` too few cross and one crossing weighs ``1 / 2 d``:
    +-43%).  The large galaxies (PSFs A, E, 8 pairs: +0.34% +- 0.10%) have
    no galaxy near ``|e| = 1``: ``R_S = 0``, their figures those of
    ``renoise``.  With each galaxy's response ``G_i d`` along the component
    alone instead of ``A`` it is -0.54% +- 0.10% (``d = 0.03``): near
    ``|e| = 1`` the response is the tensor's (``2 - 2 e_i^2``, zero there
    for unweighted moments).  What is left to do: the pipeline's own
    selection (``shear_table``: ``|e| < e_max``, the flags, the size
    sample) sheared the same way, ``R_S`` added to ``G`` per component
    in :func:`ksbcore.shear.shear`, a closed-form test.
"""

import numpy as np

__all__ = ["RENOISE_STEPS", "RENOISE_SEED", "estimator_terms", "extrapolation_weights", "renoise_bias"]

#: Added noise variances of the copies, in units of the pixel variance (total ``s = 1, 1.25, 1.5``).
RENOISE_STEPS = (0.25, 0.5)
#: Seed of the copies' noise in the pipeline (with the chip: ``default_rng((RENOISE_SEED, chip))``).
RENOISE_SEED = 20001


def estimator_terms(table):
    """``e1, e2`` and ``G_i = 2 - e^2 - lambda/2 - e . mu / 2`` (eq:epsilon_gamma) of a moments
    table (columns ``e1, e2, lam, mu1, mu2``): ``(G, 3)``."""
    e1, e2, lam, mu1, mu2 = (np.asarray(table[c], float) for c in ("e1", "e2", "lam", "mu1", "mu2"))
    return np.stack([e1, e2, 2.0 - (e1**2 + e2**2) - 0.5 * lam - 0.5 * (e1 * mu1 + e2 * mu2)], 1)


def extrapolation_weights(levels):
    """Weights ``w_j = prod_(l != j) s_l / (s_l - s_j)`` of the polynomial through the noise
    levels ``s_j`` evaluated at ``s = 0`` (module docstring); they sum to one."""
    s = np.asarray(levels, float)
    return np.array([np.prod([s[l] / (s[l] - s[j]) for l in range(s.size) if l != j]) for j in range(s.size)])


def renoise_bias(measure, image, variance, terms, *, seed, steps=RENOISE_STEPS, unit_noise=None):
    """Per-galaxy noise bias ``F(d) - F^`` of ``e1, e2, G_i`` by re-noising (module docstring).

    Parameters
    ----------
    measure : callable
        ``measure(image) -> (G, 3)`` the :func:`estimator_terms` of every galaxy measured on
        ``image`` as the data were measured (NaN where the copy is flagged).
    image : (ny, nx) array
        The pixels ``d`` (background-subtracted).
    variance : float or (ny, nx) array
        Their noise variance, ``sigma^2`` per pixel (a non-finite or negative value: no noise
        added there).
    terms : (G, 3) array
        ``F(d)``, the terms measured on the data.
    seed : int, sequence of int or numpy.random.SeedSequence
        Of the copies' noise ``n'`` (``numpy.random.default_rng(seed)``).
    steps : sequence of float
        Added variances ``k_j`` of the copies, units of ``sigma^2`` (positive, distinct).
    unit_noise : (ny, nx) array, optional
        ``n' / sigma`` itself, standard normal, instead of a draw from ``seed`` (a simulation's
        common random numbers: the same ``n'`` for one galaxy under several shears).

    Returns
    -------
    (G, 3) array
        ``F(d) - F^``, zero where ``variance`` is zero; NaN where a copy's terms are not finite.
    """
    image = np.asarray(image, float)
    variance = np.broadcast_to(np.asarray(variance, float), image.shape)
    with np.errstate(invalid="ignore"):
        sigma = np.sqrt(np.where(np.isfinite(variance) & (variance > 0), variance, 0.0))
    if unit_noise is None:
        unit_noise = np.random.default_rng(seed).standard_normal(image.shape)
    extra = np.asarray(unit_noise, float) * sigma
    weights = extrapolation_weights([1.0, *(1.0 + np.asarray(steps, float))])
    terms = np.asarray(terms, float)
    shift = np.zeros_like(terms)
    for w, k in zip(weights[1:], steps):
        # the antithetic pair cancels the copy's terms odd in n'
        copy = 0.5 * (measure(image + np.sqrt(k) * extra) + measure(image - np.sqrt(k) * extra))
        shift += w * (copy - terms)
    return -shift
