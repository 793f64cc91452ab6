"""The original BEEtag sheet 0-99keyed.pdf, photographed-like by the studio."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from gaptrack.geometry import Camera, euler_to_matrix
from gaptrack.synth.benchset import uneven_light
from gaptrack.synth.render import Quad, Renderer, finish
from gaptrack.tags import code_list
from gaptrack.tags.detect import detect


@pytest.fixture(scope="module")
def keyed_page():
    from tests.conftest import REAL

    path = REAL / "beetag" / "0-99keyed.pdf"
    if not path.exists():
        pytest.skip(f"real fixtures not found at {REAL}")
    pdfium = pytest.importorskip("pypdfium2")
    page = pdfium.PdfDocument(str(path))[0]
    raster = page.render(scale=3, grayscale=True).to_numpy()
    raster = raster[..., 0] if raster.ndim == 3 else raster
    width_m, height_m = 0.0254 * page.get_width() / 72, 0.0254 * page.get_height() / 72
    return raster.astype(np.float32) / 255.0, width_m, height_m


@pytest.mark.parametrize(("tilt_deg", "spin_deg", "blur"), [(0, 0, 0.0), (35, 12, 0.8),
                                                            (50, -8, 0.6)])
def test_photographed_sheet_gives_all_100_ids(keyed_page, tilt_deg, spin_deg, blur):
    """A 5-megapixel photo of the sheet (tags about 55 px face-on) with perspective,
    defocus blur, sensor noise and uneven light: all 100 IDs, no others."""
    texture, width_m, height_m = keyed_page
    R = euler_to_matrix(np.radians(spin_deg), 0.0, np.radians(tilt_deg))
    origin = R @ np.array([-width_m / 2, height_m / 2, 0.0])
    sheet = Quad(origin, width_m * R[:, 0], -height_m * R[:, 1], texture, 0.95, False)
    width, height = 2448, 2048
    camera = Camera.look_at("cam", [0.0, -0.02, 0.42], [0.0, 0.0, 0.0], width=width,
                            height=height, focal_px=3700.0, up=(1.0, 0.0, 0.0),
                            dist=(-0.06, 0.01, 0.0, 0.0, 0.0))
    radiance = Renderer(camera, [sheet], supersample=2, ambient_background=0.2).static_image
    if blur:
        radiance = cv2.GaussianBlur(radiance, (0, 0), blur)
    rng = np.random.default_rng(tilt_deg)
    image = finish(radiance, rng=rng, noise_sigma=3.0, vignetting=0.3,
                   lighting_gradient=uneven_light(rng, width, height))
    found = detect(image, codebook="rotation-safe")
    assert sorted(d.tag_id for d in found) == code_list("rotation-safe")[:100].tolist()
