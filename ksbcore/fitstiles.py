"""Fast decompression of the row-tiled, Rice-compressed float images ksbcore writes.

:func:`ksbcore.io.write_chip_images` (``compress=True``) writes each chip as
a FITS tile-compressed image with one tile per image row (astropy's default
tiling), ``RICE_1`` and ``SUBTRACTIVE_DITHER_2`` quantisation: the shipped
sample data and every simulated data set.  astropy decompresses such an
image tile by tile through about a dozen Python calls per tile, which for an
800 x 800 WFPC2 chip (800 tiles) costs several times the decoding itself and
was a quarter of a cold pipeline run.  :func:`decompress_rows` does the same
per-tile work -- astropy's own C Rice decoder and un-quantiser, in the same
order, so the pixels are bitwise astropy's -- with two calls per tile.

Only that one layout is taken; anything else (other algorithms, tiles of
several rows, blank values, tiles stored losslessly because they did not
quantise, another astropy whose internals differ) returns None and the caller
reads ``hdu.data`` as before.  ``tests/test_fitstiles.py`` checks the pixels
equal astropy's on every image of the sample data and on fresh files.
"""

import gzip

import numpy as np

try:  # astropy's compiled codecs (private): without them, astropy's own path
    from astropy.io.fits.hdu.compressed._compression import decompress_rice_1_c, unquantize_float_c
except ImportError:  # pragma: no cover - another astropy
    decompress_rice_1_c = unquantize_float_c = None

__all__ = ["decompress_rows"]

_DITHER_2 = 2  # SUBTRACTIVE_DITHER_2 in the FITS standard (and astropy's DITHER_METHODS)


def _setting(header, name, default):
    """A compression parameter (``ZNAMEi = name`` / ``ZVALi``) of a tile-compressed header."""
    for i in range(1, 1000):
        key = f"ZNAME{i}"
        if key not in header:
            return default
        if str(header[key]).upper() == name:
            return header.get(f"ZVAL{i}", default)
    return default


def decompress_rows(hdu):
    """The pixels of a row-tiled ``RICE_1`` / ``SUBTRACTIVE_DITHER_2``
    float32 ``CompImageHDU``, bitwise what ``hdu.data`` gives; None for any
    other HDU (the caller then reads ``hdu.data``).

    Rows that did not quantise (constant rows of a noiseless image) are stored
    losslessly in ``GZIP_COMPRESSED_DATA`` as big-endian floats, as the FITS
    standard allows, and are read as such.

    Parameters
    ----------
    hdu : astropy.io.fits.CompImageHDU (or any HDU)

    Returns
    -------
    (ny, nx) float32 array or None
    """
    bintable = getattr(hdu, "_bintable", None)
    if decompress_rice_1_c is None or bintable is None or "data" in hdu.__dict__:
        return None
    try:
        header = bintable.header
        nx, ny = header["ZNAXIS1"], header["ZNAXIS2"]
        if not (header["ZNAXIS"] == 2 and header["ZBITPIX"] == -32 and header["ZCMPTYPE"] == "RICE_1"
                and header.get("ZQUANTIZ") == "SUBTRACTIVE_DITHER_2" and header.get("ZTILE1", nx) == nx
                and header.get("ZTILE2", 1) == 1 and "ZBLANK" not in header and "BLANK" not in header
                and int(_setting(header, "BYTEPIX", 4)) == 4):
            return None
        table = bintable.data
        names = table.dtype.names
        if len(table) != ny or not {"COMPRESSED_DATA", "ZSCALE", "ZZERO"} <= set(names) or "ZBLANK" in names:
            return None
        columns = ["COMPRESSED_DATA"] + (["GZIP_COMPRESSED_DATA"] if "GZIP_COMPRESSED_DATA" in names else [])
        if any(bintable.columns[c].format.p_format != "B" for c in columns):
            return None
        # (ny, 2) heap descriptors per column: length (bytes), offset
        rice = np.asarray(table["COMPRESSED_DATA"], dtype=np.int64)
        gzipped = np.asarray(table["GZIP_COMPRESSED_DATA"], dtype=np.int64) if len(columns) == 2 else None
        lossless = rice[:, 0] <= 0
        if lossless.any() and (gzipped is None or np.any(gzipped[lossless, 0] <= 0)):
            return None
        blocksize = int(_setting(header, "BLOCKSIZE", 32))
        seed = int(header.get("ZDITHER0", 0))
        scale = np.asarray(table["ZSCALE"], dtype=np.float64).tolist()
        zero = np.asarray(table["ZZERO"], dtype=np.float64).tolist()
        heap = bintable._get_raw_data(header["PCOUNT"], np.uint8, bintable._data_offset + bintable._theap)
        ends = [d[:, 0] + d[:, 1] for d in (rice, gzipped) if d is not None]
        if heap is None or heap.size != header["PCOUNT"] or max(e.max() for e in ends) > heap.size:
            return None  # a truncated file: astropy's path says so
        heap = heap.tobytes()
    except (AttributeError, KeyError, TypeError, ValueError, OSError):
        return None
    out = np.empty((ny, nx), dtype=np.float32)
    try:
        for row, (length, offset) in enumerate(rice.tolist()):
            if length > 0:
                ints = decompress_rice_1_c(heap[offset:offset + length], blocksize, 4, nx)
                pixels = unquantize_float_c(ints[: 4 * nx], row + seed, nx, scale[row], zero[row],
                                            _DITHER_2, 0, 0, 0.0, 4)
                out[row] = np.frombuffer(pixels, dtype=np.float32, count=nx)
            else:
                length, offset = gzipped[row].tolist()
                out[row] = np.frombuffer(gzip.decompress(heap[offset:offset + length]), dtype=">f4", count=nx)
    except Exception:  # noqa: BLE001 - corrupt tiles: astropy's path gives the error
        return None
    return out
