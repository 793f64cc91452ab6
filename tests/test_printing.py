"""Printable BEEtag sheets: exact physical size, decodable tags, front arrow, input checks."""

from __future__ import annotations

import math
import re
import xml.etree.ElementTree as ET
from pathlib import Path

import cv2
import numpy as np
import pytest
from numpy.typing import NDArray

from gaptrack.errors import ConfigError
from gaptrack.tags import Codebook, code_list
from gaptrack.tags.printing import PAPER_SIZES_MM, PrintedTag, make_sheet, parse_ids

pdfium = pytest.importorskip("pypdfium2")

MM_PER_PT = 25.4 / 72
SVG = "{http://www.w3.org/2000/svg}"


def render_pdf(path: Path, dpi: float) -> list[NDArray[np.uint8]]:
    """Every page of a PDF as a grayscale image at ``dpi``."""
    doc = pdfium.PdfDocument(path)
    try:
        return [
            np.squeeze(doc[k].render(scale=dpi / 72, grayscale=True).to_numpy())
            for k in range(len(doc))
        ]
    finally:
        doc.close()


def pdf_page_sizes_mm(path: Path) -> list[tuple[float, float]]:
    doc = pdfium.PdfDocument(path)
    try:
        return [tuple(v * MM_PER_PT for v in doc[k].get_size()) for k in range(len(doc))]
    finally:
        doc.close()


def read_cells(gray: NDArray[np.uint8], tag: PrintedTag, dpi: float) -> NDArray[np.uint8]:
    """The 9x9 cells (1 = white) of a tag at its known place, sampled at cell centres."""
    cell = tag.size_mm / 9 * dpi / 25.4
    u0, v0 = tag.corners_px(dpi)[0]
    r = max(int(cell / 4), 0)
    bits = np.empty((9, 9), dtype=np.uint8)
    for i in range(9):
        for j in range(9):
            u = round(u0 + (j + 0.5) * cell)
            v = round(v0 + (i + 0.5) * cell)
            bits[i, j] = gray[v - r : v + r + 1, u - r : u + r + 1].mean() > 128
    return bits


def read_tag(gray: NDArray[np.uint8], tag: PrintedTag, dpi: float, list_name: str) -> int:
    """Decode one upright tag: check the black and white rings, decode the data cells."""
    bits = read_cells(gray, tag, dpi)
    ring = np.ones((9, 9), dtype=bool)
    ring[1:-1, 1:-1] = False
    assert not bits[ring].any(), f"tag {tag.tag_id}: black ring broken"
    inner = np.zeros((9, 9), dtype=bool)
    inner[1:-1, 1:-1] = True
    inner[2:-2, 2:-2] = False
    assert bits[inner].all(), f"tag {tag.tag_id}: white ring broken"
    decoded = Codebook.named(list_name).decode(bits[2:7, 2:7])
    assert decoded.rotation == 0, f"tag {tag.tag_id} not upright"
    return decoded.tag_id


def mm_window(gray: NDArray[np.uint8], box: tuple[float, float, float, float], dpi: float):
    """Pixels whose centres lie inside the box (left, top, right, bottom) in page mm."""
    left, top, right, bottom = (round(c * dpi / 25.4) for c in box)
    return gray[top:bottom, left:right]


@pytest.fixture(scope="module")
def two_page_pdf(tmp_path_factory) -> tuple:
    ids = code_list("rotation-safe")[:20].tolist()
    path = tmp_path_factory.mktemp("pdf") / "sheet.pdf"
    layout = make_sheet(ids, 40.0, path, list_name="rotation-safe")
    return ids, layout


@pytest.fixture(scope="module")
def small_png(tmp_path_factory) -> tuple:
    ids = code_list("master")[100:220].tolist()
    path = tmp_path_factory.mktemp("png") / "sheet.png"
    layout = make_sheet(ids, 4.0, path, dpi=300)
    return ids, layout, cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)


# --- physical size -------------------------------------------------------------------


def test_svg_tag_square_and_page_are_exact(tmp_path):
    layout = make_sheet([1, 4, 9], 16.0, tmp_path / "s.svg")
    root = ET.parse(layout.files[0]).getroot()
    width, height = (float(root.get(k).removesuffix("pt")) * MM_PER_PT for k in ("width", "height"))
    assert width == pytest.approx(210.0, abs=1e-4)
    assert height == pytest.approx(297.0, abs=1e-4)
    for tag in layout.tags:
        group = root.find(f".//{SVG}g[@id='tag-{tag.tag_id}']")
        d = group.find(f"{SVG}path").get("d")
        xy = np.array(re.findall(r"[-\d.]+", d), dtype=float).reshape(-1, 2) * MM_PER_PT
        # SVG y runs down from the page top, like the layout's mm
        np.testing.assert_allclose(xy.min(0), [tag.x_mm, tag.y_mm], atol=1e-4)
        np.testing.assert_allclose(xy.max(0) - xy.min(0), [16.0, 16.0], atol=1e-4)


def test_pdf_tag_measures_size_mm_at_600_dpi(tmp_path):
    dpi = 600
    layout = make_sheet([1, 4], 16.0, tmp_path / "s.pdf")
    ((w, h),) = pdf_page_sizes_mm(layout.files[0])
    assert (w, h) == (pytest.approx(210.0, abs=0.01), pytest.approx(297.0, abs=0.01))
    gray = render_pdf(layout.files[0], dpi)[0]
    expected = 16.0 * dpi / 25.4  # 377.95 px
    cell_mm = 16.0 / 9
    for tag in layout.tags:
        x, y = tag.x_mm, tag.y_mm
        # rows inside the top black ring, columns inside the left black ring; the window
        # reaches into the white cut margin on both sides, so antialiased edges count
        # by their coverage and the dark sum is the length in pixels
        rows = mm_window(gray, (x - 0.5, y + 0.2 * cell_mm, x + 16.5, y + 0.8 * cell_mm), dpi)
        cols = mm_window(gray, (x + 0.2 * cell_mm, y - 0.5, x + 0.8 * cell_mm, y + 16.5), dpi)
        width_px = (1 - rows / 255.0).sum(1)
        height_px = (1 - cols / 255.0).sum(0)
        assert np.abs(width_px - expected).max() < 0.5
        assert np.abs(height_px - expected).max() < 0.5


def test_letter_page_size(tmp_path):
    layout = make_sheet([1], 10.0, tmp_path / "s.pdf", paper="Letter")
    assert layout.page_size_mm == PAPER_SIZES_MM["Letter"]
    ((w, h),) = pdf_page_sizes_mm(layout.files[0])
    assert w == pytest.approx(215.9, abs=0.01) and h == pytest.approx(279.4, abs=0.01)


def test_png_page_has_paper_pixels(small_png):
    gray = small_png[2]
    # matplotlib truncates the pixel count; the scale stays exactly 300 px per inch
    assert gray.shape == (int(297 * 300 / 25.4), int(210 * 300 / 25.4))


# --- round trip ----------------------------------------------------------------------


def test_png_round_trip(small_png):
    ids, layout, gray = small_png
    assert layout.n_pages == 1 and layout.files[0].name == "sheet.png"
    assert [t.tag_id for t in layout.tags] == ids
    assert [read_tag(gray, t, 300, "master") for t in layout.tags] == ids


def test_multi_page_pdf_round_trip(two_page_pdf):
    ids, layout = two_page_pdf
    assert layout.n_pages == 2 and len(layout.files) == 1
    pages = render_pdf(layout.files[0], 150)
    assert len(pages) == 2
    assert (
        pdf_page_sizes_mm(layout.files[0])
        == [(pytest.approx(210.0, abs=0.01), pytest.approx(297.0, abs=0.01))] * 2
    )
    assert layout.on_page(0) and layout.on_page(1)
    decoded = [read_tag(pages[t.page], t, 150, "rotation-safe") for t in layout.tags]
    assert decoded == ids


def test_placements_lie_inside_the_margins(two_page_pdf):
    _, layout = two_page_pdf
    w, h = layout.page_size_mm
    for t in layout.tags:
        (x0, y0), (x1, y1) = t.corners_mm.min(0), t.corners_mm.max(0)
        assert 10.0 < x0 and x1 < w - 10.0 and 10.0 < y0 and y1 < h - 10.0
        assert t.arrow_mm[2] < w - 10.0


def test_multi_page_svg_files_are_numbered(tmp_path):
    ids = code_list("master")[:20].tolist()
    layout = make_sheet(ids, 40.0, tmp_path / "tags.svg")
    assert [f.name for f in layout.files] == ["tags-1.svg", "tags-2.svg"]
    assert all(f.exists() for f in layout.files) and not (tmp_path / "tags.svg").exists()
    for page, file in enumerate(layout.files):
        text = file.read_text()
        assert all(f'id="tag-{t.tag_id}"' in text for t in layout.on_page(page))
        assert "<image" not in text  # vector only


def test_no_seams_between_black_cells(small_png):
    """Vertically adjacent black cells merge: no light line where their runs meet."""
    _, layout, gray = small_png
    dpi = 300
    for t in layout.tags[:40]:
        black = read_cells(gray, t, dpi) == 0
        cell = t.size_mm / 9 * dpi / 25.4
        u0, v0 = t.corners_px(dpi)[0]
        for i, j in zip(*np.nonzero(black[:-1] & black[1:]), strict=True):
            v = v0 + (i + 1) * cell  # shared edge
            u = round(u0 + (j + 0.5) * cell)
            assert gray[math.floor(v) : math.ceil(v) + 1, u].max() < 20


# --- front arrow ---------------------------------------------------------------------


def test_arrow_is_on_the_front_side_and_points_forward(small_png):
    _, layout, gray = small_png
    dpi = 300
    first_column = min(t.x_mm for t in layout.tags)
    for t in layout.tags:
        left, top, right, bottom = t.arrow_mm
        clearance = left - (t.x_mm + t.size_mm)  # front edge to arrow tail
        assert clearance > 0
        arrow = mm_window(gray, t.arrow_mm, dpi) < 100
        assert arrow.any()
        # head (front half) spans more rows than the shaft (rear half)
        half = arrow.shape[1] // 2
        assert arrow[:, half:].any(1).sum() > 2 * arrow[:, :half].any(1).sum()
        # mirrored behind the tag: nothing dark (light-grey cut lines are allowed); left
        # of the first column the whole mirrored arrow box must be blank
        reach = clearance + (right - left if t.x_mm == first_column else 0.0)
        behind = (t.x_mm - reach, top, t.x_mm - 0.2, bottom)
        assert mm_window(gray, behind, dpi).min() > 150


# --- bad inputs ----------------------------------------------------------------------


def test_ids_outside_the_list_are_named(tmp_path):
    not_robust = sorted(set(code_list("master")[:50].tolist()) - set(code_list("robust")))[:2]
    with pytest.raises(ConfigError, match=rf"{not_robust[0]}, {not_robust[1]}"):
        make_sheet(not_robust, 10.0, tmp_path / "s.pdf", list_name="robust")
    with pytest.raises(ConfigError, match="40000"):
        make_sheet([1, 40000], 10.0, tmp_path / "s.pdf")
    assert not (tmp_path / "s.pdf").exists()


@pytest.mark.parametrize(
    "kwargs",
    [
        {"ids": []},
        {"ids": [1, 4, 1]},
        {"ids": [1.5]},
        {"size_mm": 1.9},
        {"size_mm": float("nan")},
        {"size_mm": 250.0},
        {"size_mm": 180.0, "paper": "Letter", "margin_mm": 20.0},
        {"path": "s.jpg"},
        {"path": "s"},
        {"path": "missing/s.pdf"},
        {"paper": "A5"},
        {"list_name": "nope"},
        {"margin_mm": -1.0},
        {"path": "s.png", "dpi": 0},
    ],
)
def test_bad_inputs_raise_config_error(tmp_path, kwargs):
    args = {"ids": [1, 4], "size_mm": 10.0, "path": "s.pdf"} | kwargs
    args["path"] = tmp_path / args["path"]
    with pytest.raises(ConfigError):
        make_sheet(args.pop("ids"), args.pop("size_mm"), args.pop("path"), **args)
    assert not any(tmp_path.iterdir())


def test_too_large_error_says_what_fits(tmp_path):
    with pytest.raises(ConfigError, match="do not fit on A4") as info:
        make_sheet([1], 250.0, tmp_path / "s.pdf")
    assert "printable area" in info.value.hint


# --- parse_ids -----------------------------------------------------------------------


def test_parse_ids():
    assert parse_ids("1,5,10-12") == [1, 5, 10, 11, 12]
    assert parse_ids(" 7 , 3 - 4 ") == [7, 3, 4]
    assert parse_ids("32767") == [32767]


@pytest.mark.parametrize("text", ["", "1,,2", "a", "1.5", "5-3", "0", "1-40000", "-3", "1,1-3"])
def test_parse_ids_rejects(text):
    with pytest.raises(ConfigError):
        parse_ids(text)


def test_pdf_sheet_round_trips_through_the_detector(tmp_path):
    """Rasterise a printed PDF and find every tag with gaptrack's own detector."""
    from gaptrack.tags.detect import detect

    ids = [int(i) for i in code_list("master")[100:130]]
    layout = make_sheet(ids, 12.0, tmp_path / "sheet.pdf")
    dpi = 150
    gray = render_pdf(layout.files[0], dpi)[0]
    found = {d.tag_id: d for d in detect(gray)}
    assert set(found) == set(ids)
    # pdfium rounds the page up to whole pixels: use the raster's actual scale per axis
    scale = np.array(gray.shape[::-1]) / np.array(layout.page_size_mm)
    for tag in layout.tags:
        corners = np.asarray(tag.corners_mm) * scale - 0.5
        np.testing.assert_allclose(found[tag.tag_id].corners, corners, atol=0.15)
