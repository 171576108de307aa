"""The scene of ``shear_recovery.py`` and ``noise_bias.py``: the galaxies, stars and
PSFs they draw and measure.

Constants (stamp side, omega*, intrinsic distortion, orientations, sub-pixel
phases, shears, sizes, the six WFPC2 PSFs A-F), the GalSim drawing of a
galaxy mosaic, and :class:`Setup`: one PSF (optics, pixel, charge diffusion,
optionally the camera distortion) with its star moments, interlaced and built
effective PSFs and deconvolution kernels.  See ``shear_recovery.py``'s
docstring for what the study does with them.
"""

import numpy as np

STAMP = 96  # px, stamp side: the exact method's fourth-order kernels need ~12 omega_t
OMEGA_STAR = 2.0  # px, the paper's stellar weight width (section "Tiny Tim")
E_INTRINSIC = 0.3  # distortion |e| = (a^2 - b^2)/(a^2 + b^2) of every galaxy
N_ORIENT = 8
N_PHASE = 4  # stars on an N_PHASE x N_PHASE grid of sub-pixel phases (also the oversampling)
PAD = 8  # px of empty border around the mosaic of stamps
#: Every galaxy is drawn at 4 sub-pixel phases u + {0, 1/2}^2.  The image is
#: band-limited by the optics (cut-off 1.4 cycles/px at 800 nm), so the
#: aliasing of a pixel sum only has frequencies n in {-1, 0, 1}^2 \ 0 in the
#: phase; the half-pixel set cancels them all: the mean of the 4 sums is the
#: integral.
HALF_PIXEL_PHASES = np.array([(0.0, 0.0), (0.5, 0.0), (0.0, 0.5), (0.5, 0.5)]) - 0.25
SHEARS = np.array([(0.02, 0.05), (-0.02, -0.05), (0.05, -0.02), (-0.05, 0.02)])
#: Half-light radii, px, per profile: spanning the small and large bins.
SIZES = {"exp": (1.0, 1.4, 2.0, 3.0), "deV": (0.9, 1.4, 2.0, 3.0, 4.5)}
#: PSFs: label -> (chip, x, y, focus_um).  |e^p| at omega* = 2 (no camera):
#: A 0.10 (chip centre), B 0.14 (chip edge), C 0.02, D 0.22 (corner, extreme focus).
PSFS = {
    "A": ("WF3 (400,400) -1.5um", 3, 400.0, 400.0, -1.5),
    "B": ("WF3 (100,700) -1.5um", 3, 100.0, 700.0, -1.5),
    "C": ("WF2 (700,100) +2.0um", 2, 700.0, 100.0, 2.0),
    "D": ("WF4 (100,100) -5.0um", 4, 100.0, 100.0, -5.0),
    # Added with the built-PSF method and never tuned on: strong defocus at two other corners.
    "E": ("WF2 (60,740) +5.0um", 2, 60.0, 740.0, 5.0),
    "F": ("WF4 (740,740) -6.0um", 4, 740.0, 740.0, -6.0),
}
METHODS = ("paper", "improved", "impr@w", "exact", "built", "KSB")
#: Methods the noise run (--noise) measures on the noisy images.
NOISE_METHODS = ("paper", "improved", "built")
#: Stars of the built PSF: this many at random sub-pixel positions, flux S/N
#: log-uniform in STAR_SNR (pixel noise; 0.2 px errors on the starting positions).
N_STARS = 100
STAR_SNR = (300.0, 3000.0)
STAR_PITCH = 40  # px between stars (isolated within the 32-px PSF stamp)


def draw_stamp(profile, offset):
    import galsim

    from ksbcore.simulate.optics import charge_diffusion

    image = galsim.ImageD(STAMP, STAMP, scale=1.0)
    image.setOrigin(0, 0)
    centre = galsim.PositionD(STAMP // 2 + offset[0], STAMP // 2 + offset[1])
    profile.drawImage(image=image, method="auto", center=centre)
    return charge_diffusion(image.array)


def mosaic(stamps):
    """Tile stamps in one image; returns it and the stamp origins (x0, y0)."""
    n = len(stamps)
    cols = int(np.ceil(np.sqrt(n)))
    rows = int(np.ceil(n / cols))
    image = np.zeros((rows * STAMP + 2 * PAD, cols * STAMP + 2 * PAD))
    x0 = (np.arange(n) % cols) * STAMP + PAD
    y0 = (np.arange(n) // cols) * STAMP + PAD
    for k, s in enumerate(stamps):
        image[y0[k]:y0[k] + STAMP, x0[k]:x0[k] + STAMP] = s
    return image, x0, y0


def measure_mosaic(stamps, offsets, omega):
    from ksbcore.moments import measure_moments

    image, x0, y0 = mosaic(stamps)
    x = x0 + STAMP // 2 + offsets[:, 0]
    y = y0 + STAMP // 2 + offsets[:, 1]
    return measure_moments(image, x, y, omega), image


class Setup:
    """One PSF orientation: the optical PSF, the camera, the star moments."""

    def __init__(self, chip, x, y, focus, rotate, camera, rng, control=False):
        import galsim

        from ksbcore.simulate.optics import apply_jacobian, wfpc2_psf

        psf = wfpc2_psf(chip, x, y, focus_um=focus)
        if control:
            # Control: an elliptical Gaussian of about the same size and e as this PSF
            core = galsim.hsm.FindAdaptiveMom(psf.drawImage(nx=64, ny=64, scale=0.1, method="no_pixel"))
            psf = galsim.Gaussian(sigma=core.moments_sigma * 0.1).shear(core.observed_shape)
        if rotate:
            psf = psf.rotate(90 * galsim.degrees)
        self.phi = np.zeros((2, 2))
        if camera:
            from ksbcore.wfpc2 import distortion_matrix

            self.phi = distortion_matrix(chip, [x], [y])[0]
        self.jac = np.eye(2) + self.phi
        self.optics = psf
        self.apply_jacobian = apply_jacobian
        # Stars on a regular grid of sub-pixel phases: at WF sampling the weighted
        # moments of one star depend on its phase by ~10%; their mean over phases
        # is the moment of the pixel-convolved PSF, and interlaced they sample
        # the effective PSF at 1/N_PHASE px (for the "exact" method).
        phases = np.arange(N_PHASE) / N_PHASE
        self.star_offsets = np.array([(a, b) for b in phases for a in phases])
        self.star_stamps = [draw_stamp(apply_jacobian(psf, self.jac), o) for o in self.star_offsets]
        # GalSim's adaptive moments collapse on a WF star centred on a pixel;
        # one centred on a pixel corner converges.
        self.psf_image = galsim.ImageD(draw_stamp(apply_jacobian(psf, self.jac), (0.5, 0.5)), scale=1.0)
        self._kernels = {}
        self._psf_cache = {}
        self.seed = int(rng.integers(2**31))

    def psf_at(self, omega_star, method):
        """Mean camera-corrected PSF moments of the stars measured at omega_star."""
        from astropy.table import Table

        from ksbcore.psf import PSF_COLUMNS, correct_psf_distortion, psf_moments

        key = (round(float(omega_star), 6), method)
        if key not in self._psf_cache:
            stars, _ = measure_mosaic(self.star_stamps, self.star_offsets, omega_star)
            p = correct_psf_distortion(psf_moments(stars, method=method), self.phi)
            row = {c: [float(np.mean(p[c]))] for c in PSF_COLUMNS}
            row["flags"] = [int(np.bitwise_or.reduce(np.asarray(p["flags"])))]
            self._psf_cache[key] = Table(row)
        return self._psf_cache[key]

    def built_psf(self):
        """The effective PSF built from N_STARS noisy stars at random sub-pixel positions (cached)."""
        if not hasattr(self, "_built"):
            import galsim

            from ksbcore import build_psf_image
            from ksbcore.simulate.optics import charge_diffusion

            rng = np.random.default_rng(self.seed + 7)
            n_side = int(np.ceil(np.sqrt(N_STARS)))
            side = (n_side + 1) * STAR_PITCH
            image = galsim.ImageD(side, side, scale=1.0)
            image.setOrigin(0, 0)
            k = np.arange(N_STARS)
            x = STAR_PITCH * (k % n_side + 1) + rng.uniform(-0.5, 0.5, k.size)
            y = STAR_PITCH * (k // n_side + 1) + rng.uniform(-0.5, 0.5, k.size)
            snr = np.exp(rng.uniform(*np.log(STAR_SNR), k.size))
            sigma = 1.0
            star = self.apply_jacobian(self.optics, self.jac)
            for a, b, sn in zip(x, y, snr):
                # flux for a flux S/N sn against unit pixel noise over the ~10 px^2 the light covers
                stamp = star.withFlux(sn * sigma * np.sqrt(10.0)).drawImage(
                    nx=STAR_PITCH, ny=STAR_PITCH, scale=1.0, center=galsim.PositionD(a, b))
                image[stamp.bounds & image.bounds] += stamp[stamp.bounds & image.bounds]
            pixels = charge_diffusion(image.array) + rng.normal(0, sigma, image.array.shape)
            self._built = build_psf_image(pixels, x + rng.normal(0, 0.2, k.size), y + rng.normal(0, 0.2, k.size),
                                          variance=sigma**2)
        return self._built

    def kernel(self, omega_t):
        """Deconvolved-weight kernels from the interlaced star stamps (cached)."""
        from ksbcore.deconvolve import DeconvolvedWeight, interlace_stars

        key = round(float(omega_t), 6)
        if key not in self._kernels:
            if not hasattr(self, "psf_fine"):
                self.psf_fine = interlace_stars(self.star_stamps, self.star_offsets, N_PHASE)
            self._kernels[key] = DeconvolvedWeight(self.psf_fine, N_PHASE, omega_t, size=STAMP, phi=self.phi)
        return self._kernels[key]

    def observe(self, galaxy):
        import galsim

        return self.apply_jacobian(galsim.Convolve(galaxy, self.optics), self.jac)


def galaxy_profile(kind, hlr):
    import galsim

    return galsim.Exponential(half_light_radius=hlr) if kind == "exp" else galsim.DeVaucouleurs(
        half_light_radius=hlr)


def omega_rule(setup, kind, hlr):
    """omega = max(2, r_half') of the round unsheared galaxy after the PSF."""
    import galsim

    image = galsim.ImageD(draw_stamp(setup.observe(galaxy_profile(kind, hlr)), (0.0, 0.0)), scale=1.0)
    image.setOrigin(0, 0)
    r_half = galsim.hsm.FindAdaptiveMom(image, strict=False)  # centre estimate only
    centre = r_half.moments_centroid if r_half.moments_status == 0 else galsim.PositionD(STAMP // 2, STAMP // 2)
    yy, xx = np.indices(image.array.shape)
    r = np.hypot(xx - centre.x, yy - centre.y).ravel()
    order = np.argsort(r)
    cum = np.cumsum(image.array.ravel()[order])
    return max(OMEGA_STAR, float(r[order][np.searchsorted(cum, 0.5 * cum[-1])]))


def stack_tables(tables):
    from astropy.table import vstack

    return vstack(tables, metadata_conflicts="silent")
