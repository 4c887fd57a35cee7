"""The twin's stars beyond the catalog copied from the frame (``faint_source="frame"``).

A "real" frame is rendered from the Hipparcos catalog plus stars the catalog
lacks, at known positions and magnitudes, through a vignetted detector; its
twin (whose catalog is Hipparcos alone) must put those stars back where the
frame has them, as bright as they were rendered.  The references are the
injected stars' positions and magnitudes.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from startrack.attitude import from_radec_roll
from startrack.catalog import Catalog, vectors_to_radec
from startrack.render import GaussianPSF, Photometry, RenderConfig, Renderer
from startrack.twin import TwinConfig, digital_twin
from startrack.twin.faint import with_stars
from startrack.twin.scene import FIRST_FRAME_STAR_ID

GAIN, BIAS, READ_E, SKY_E_PER_S, EXPOSURE_S = 2.0, 100.0, 5.0, 2000.0, 0.2
VIGNETTING = (-0.25, 0.0)
ATTITUDE = (83.8, -5.4, 20.0)
N_INJECTED = 40
INJECTED_ID = 30_000_000


@pytest.fixture(scope="module")
def scene(seed_camera, known_detector):
    camera = seed_camera
    rot = from_radec_roll(*ATTITUDE)
    full = Catalog.load()
    rng = np.random.default_rng(7)
    # Injected stars 5-6.75 mag (SNR 18-90 in 0.2 s under this sky), 40 px inside the
    # edges, >= 12 px from any catalog star.
    cx, cy, _ = camera.vector_to_pixel(rot.apply(full.vectors))
    taken = cKDTree(np.column_stack([cx[np.isfinite(cx)], cy[np.isfinite(cx)]]))
    xy = []
    while len(xy) < N_INJECTED:
        p = rng.uniform([40, 40], [camera.width_px - 40, camera.height_px - 40])
        if taken.query(p)[0] > 12 and all(np.hypot(*(p - q)) > 12 for q in xy):
            xy.append(p)
    xy = np.array(xy)
    mag = rng.uniform(5.0, 6.75, N_INJECTED)
    ra, dec = vectors_to_radec(rot.inv().apply(camera.pixel_to_vector(xy[:, 0], xy[:, 1])))
    sky = with_stars(
        full, first_id=INJECTED_ID, ra_rad=ra, dec_rad=dec, mag=mag,
        bv_mag=np.full(N_INJECTED, math.nan), suffix="injected",
    )  # fmt: skip
    det = known_detector(
        camera, gain=GAIN, bias=BIAS, read_e=READ_E, sky_e_per_s=SKY_E_PER_S,
        vignetting=VIGNETTING,
    )  # fmt: skip
    config = RenderConfig(
        exposure_s=EXPOSURE_S,
        mag_limit_mag=12.0,
        psf=GaussianPSF(sigma_px=1.0),
        detector=det,
        photometry=Photometry(colour=False),
    )
    frame = Renderer(camera, config, catalog=sky).render(ATTITUDE, rng=3)
    twin = digital_twin(frame, camera, config=TwinConfig(bias_adu=BIAS), name="scene")
    return frame, twin


def _injected(frame):
    truth = frame.stars
    sel = np.asarray(truth["hip"]) >= INJECTED_ID
    return truth[sel]


def test_copies_at_the_injected_stars(scene):
    """Every injected star the frame detects is copied at its position and magnitude."""
    frame, twin = scene
    assert twin.faint_source == "frame"
    injected = _injected(frame)
    assert len(injected) == N_INJECTED
    truth_xy = np.column_stack([injected["x_px"], injected["y_px"]])
    real = twin.real.stars
    d_real, j_real = cKDTree(np.column_stack([real["x_px"], real["y_px"]])).query(truth_xy)
    assert np.all(d_real < 1.0)  # SNR >= 18: all detected
    snr = np.asarray(real["snr"], float)[j_real]
    sigma = np.asarray(real["sigma_px"], float)[j_real]
    rendered = twin.twin_frame.stars
    copies = rendered[np.asarray(rendered["hip"]) >= FIRST_FRAME_STAR_ID]
    assert len(copies) == twin.n_faint_stars
    # Nothing else of the frame is copied: its other detections are catalog stars (a blend
    # or two of them may be left unidentified and more than 2 px from either star).
    assert N_INJECTED <= len(copies) <= N_INJECTED + 2
    d, k = cKDTree(np.column_stack([copies["x_px"], copies["y_px"]])).query(truth_xy)
    # At the frame's centroid of the star (through the camera and attitude and back): within
    # its error, sigma_px per axis (5 sigma radial).
    assert np.all(d < 5.0 * sigma), np.round(d / sigma, 1)
    # Magnitudes through the frame's zero point and vignetting: the centroider's flux bias
    # is in the zero point too, so a copy is as bright as the star was rendered, to its
    # noise (1.0857 / SNR) and the zero point's own error (0.01-0.02 mag).
    dm = np.asarray(copies["mag"])[k] - np.asarray(injected["mag"])
    assert abs(float(np.median(dm))) < 0.03, np.median(dm)
    assert np.all(np.abs(dm) < 4.0 * 1.0857 / snr + 0.03), np.round(dm, 3)


def test_twin_detects_the_copies(scene):
    """The twin detects its copies, and as many stars as the frame."""
    _, twin = scene
    rendered = twin.twin_frame.stars
    copies = rendered[np.asarray(rendered["hip"]) >= FIRST_FRAME_STAR_ID]
    st = twin.twin.stars
    d, _ = cKDTree(np.column_stack([st["x_px"], st["y_px"]])).query(
        np.column_stack([copies["x_px"], copies["y_px"]])
    )
    assert np.count_nonzero(d < 1.0) >= len(copies) - 1
    c = twin.comparison()["n_detected"]
    n = c["real"]
    # Same stars, independent noise: the counts agree to the near-threshold stars' noise.
    assert abs(c["twin"] - n) <= 3 * math.sqrt(0.1 * n) + 2, c


def test_faint_source_checked():
    from startrack.errors import ConfigError

    with pytest.raises(ConfigError, match="unknown faint_source 'tycho'; allowed: frame, model"):
        TwinConfig(faint_source="tycho")
