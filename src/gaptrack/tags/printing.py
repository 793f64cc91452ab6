"""Printable BEEtag sheets as PDF, SVG or PNG.

Every tag is drawn as vector shapes at its exact physical size: the side of its outer
black square is ``size_mm`` (docs/conventions.md). Around it lies a white cut margin
bounded by a light-grey cut line; to the right of the cut line, on the tag's **front**
side, an arrow points forward and the tag's ID is printed above the arrow, so the tag
can be glued facing forward. Arrow and label lie outside the cut line: the piece cut out
carries only the tag and its white margin, so nothing dark sits next to the black border.

Page coordinates (:class:`SheetLayout`, :class:`PrintedTag`) are millimetres from the
page's top-left corner, x to the right and y down, like image pixels. A point at
``(x_mm, y_mm)`` appears in a rendering at ``dpi`` at pixel coordinates
``mm * dpi / 25.4 - 0.5`` (pixel centres at integers, see :meth:`PrintedTag.corners_px`).

Print at 100 % ("actual size"); the footer of each page carries a 50 mm scale bar to
check the printer.
"""

from __future__ import annotations

import math
import operator
import re
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import matplotlib
import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_pdf import PdfPages
from matplotlib.figure import Figure
from matplotlib.patches import PathPatch, Polygon, Rectangle
from matplotlib.path import Path as MplPath
from numpy.typing import NDArray

from gaptrack.errors import ConfigError
from gaptrack.tags.codebook import MAX_ID, TAG_CELLS, code_list, tag_image

PAPER_SIZES_MM: dict[str, tuple[float, float]] = {"A4": (210.0, 297.0), "Letter": (215.9, 279.4)}
MIN_SIZE_MM = 2.0
FORMATS = (".pdf", ".svg", ".png")

_MM_PER_INCH = 25.4
_PT_PER_INCH = 72.0
_CUT_LINE_MM = 0.1
_CUT_GREY = "0.75"
_ARROW_PAD_MM = 1.0  # cut line to arrow tail
_ARROW_LENGTH_MM = 4.0
_ARROW_WIDTH_MM = 1.6  # across the head
_ARROW_HEAD_MM = 1.4  # along the head
_ARROW_SHAFT_MM = 0.5
_LABEL_GAP_MM = 0.4  # label baseline box to arrow head
_DIGIT_EM = 0.65  # generous digit advance of DejaVu Sans, in em
_FOOTER_MM = 6.0
_FOOTER_PT = 6.0
_SCALE_BAR_MM = 50.0
_RC = {
    "savefig.bbox": "standard",  # never 'tight': the page size must stay exact
    "savefig.transparent": False,
    "text.usetex": False,
    "font.family": "DejaVu Sans",
    "svg.fonttype": "path",
}


@dataclass(frozen=True)
class PrintedTag:
    """Where one tag was drawn.

    Attributes
    ----------
    tag_id : int
    page : int
        0-based page index (see :attr:`SheetLayout.files`).
    x_mm, y_mm : float
        Top-left corner of the outer black square, mm from the page's top-left corner.
    size_mm : float
        Side of the outer black square.
    arrow_mm : tuple of float
        Bounding box ``(left, top, right, bottom)`` of the front arrow, mm.
    """

    tag_id: int
    page: int
    x_mm: float
    y_mm: float
    size_mm: float
    arrow_mm: tuple[float, float, float, float]

    @property
    def corners_mm(self) -> NDArray[np.float64]:
        """The four corners (4, 2) in the order of docs/conventions.md: TL, TR, BR, BL."""
        x0, y0, s = self.x_mm, self.y_mm, self.size_mm
        return np.array([[x0, y0], [x0 + s, y0], [x0 + s, y0 + s], [x0, y0 + s]])

    def corners_px(self, dpi: float) -> NDArray[np.float64]:
        """Corners (4, 2) in pixels (centres at integers) of the page rendered at ``dpi``."""
        return self.corners_mm * (dpi / _MM_PER_INCH) - 0.5


@dataclass(frozen=True)
class SheetLayout:
    """What :func:`make_sheet` wrote and where each tag is.

    Attributes
    ----------
    files : tuple of Path
        For PDF one file holding all pages; for SVG and PNG one file per page
        (``files[page]``).
    paper : str
    page_size_mm : tuple of float
        Page width and height.
    size_mm : float
    list_name : str
    n_pages : int
    tags : tuple of PrintedTag
        In the order of the requested IDs.
    """

    files: tuple[Path, ...]
    paper: str
    page_size_mm: tuple[float, float]
    size_mm: float
    list_name: str
    n_pages: int
    tags: tuple[PrintedTag, ...]

    def on_page(self, page: int) -> list[PrintedTag]:
        """Placements on one 0-based page."""
        return [t for t in self.tags if t.page == page]


def parse_ids(text: str) -> list[int]:
    """Parse an ID list such as ``"1,5,10-20"`` (ranges inclusive) in the given order.

    Whitespace is ignored. Empty items, descending ranges, IDs outside 1..32767 and
    duplicates raise :class:`~gaptrack.errors.ConfigError`, because each of them is far
    more likely a typo than intended.
    """
    ids: list[int] = []
    items = text.split(",")
    for raw in items:
        item = re.sub(r"\s+", "", raw)
        match = re.fullmatch(r"(\d+)(?:-(\d+))?", item)
        if match is None:
            raise ConfigError(
                f"cannot read {raw.strip()!r} in the ID list {text!r}",
                hint='write IDs and inclusive ranges separated by commas, e.g. "1,5,10-20"',
            )
        first = int(match[1])
        last = first if match[2] is None else int(match[2])
        if last < first:
            raise ConfigError(
                f"range {item!r} in the ID list runs backwards", hint=f"write {last}-{first}"
            )
        if first < 1 or last > MAX_ID:
            raise ConfigError(f"ID list item {item!r} leaves 1..{MAX_ID}")
        ids.extend(range(first, last + 1))
    _reject_duplicates(ids)
    return ids


def make_sheet(
    ids: Iterable[int],
    size_mm: float,
    path: str | Path,
    *,
    paper: str = "A4",
    list_name: str = "master",
    margin_mm: float = 10.0,
    gap_mm: float = 2.0,
    cut_margin_mm: float | None = None,
    label_pt: float = 6.0,
    dpi: int = 600,
) -> SheetLayout:
    """Draw BEEtags at exact physical size on printable pages.

    Parameters
    ----------
    ids : iterable of int
        Tag IDs, each in code list ``list_name`` and given once; drawn in this order,
        row by row.
    size_mm : float
        Side of each tag's outer black square (at least 2 mm).
    path : str or Path
        Output file; ``.pdf``, ``.svg`` or ``.png``. A PDF holds all pages. SVG and PNG
        hold one page each: when the tags need several pages, ``name.svg`` becomes
        ``name-1.svg``, ``name-2.svg``, ... and ``name.svg`` itself is not written.
    paper : {"A4", "Letter"}
    list_name : {"master", "rotation-safe", "robust"}
        Code list the IDs are checked against (the list the detector will decode with).
    margin_mm : float
        Blank border of the page; printers cannot print to the edge.
    gap_mm : float
        Space between neighbouring tag slots.
    cut_margin_mm : float, optional
        White space between the black square and the cut line; default one cell
        (``size_mm / 9``) but at least 0.5 mm. BEEtag detection needs white around
        the black border.
    label_pt : float
        Font size of the ID labels.
    dpi : int
        Resolution of PNG output; ignored for PDF and SVG. The PNG's pixel count is
        truncated to whole pixels (up to 1 px short at the right and bottom edge); the
        scale stays exactly ``dpi`` pixels per inch and is stored in the file.

    Returns
    -------
    SheetLayout
        The files written and the position of every tag.

    Raises
    ------
    ConfigError
        IDs outside the list or repeated, a size below 2 mm or too large for the page,
        an unknown paper or extension, a missing output directory.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in FORMATS:
        raise ConfigError(
            f"cannot write a tag sheet as {path.suffix or 'a file without extension'!r}",
            hint=f"use one of {', '.join(FORMATS)}",
            path=path,
        )
    if not path.parent.is_dir():
        raise ConfigError("the output directory does not exist", path=path)
    page_w, page_h = _paper_size(paper)
    tag_ids = _checked_ids(ids, list_name)
    _check_number("margin_mm", margin_mm, minimum=0.0)
    _check_number("gap_mm", gap_mm, minimum=0.0)
    _check_number("label_pt", label_pt, minimum=1.0)
    if cut_margin_mm is not None:
        _check_number("cut_margin_mm", cut_margin_mm, minimum=0.0)
    if suffix == ".png" and not (isinstance(dpi, int | np.integer) and dpi > 0):
        raise ConfigError(f"dpi must be a positive integer, got {dpi!r}")
    _check_number("size_mm", size_mm, minimum=MIN_SIZE_MM)
    size_mm = float(size_mm)
    cut = max(size_mm / TAG_CELLS, 0.5) if cut_margin_mm is None else float(cut_margin_mm)

    placements, n_pages = _plan(
        tag_ids, size_mm, (page_w, page_h), paper, margin_mm, gap_mm, cut, label_pt
    )
    if suffix == ".pdf" or n_pages == 1:
        files = (path,)
    else:
        files = tuple(path.with_name(f"{path.stem}-{k + 1}{path.suffix}") for k in range(n_pages))

    with matplotlib.rc_context(_RC):
        figures = (
            _draw_page(
                [t for t in placements if t.page == k],
                (page_w, page_h),
                cut,
                label_pt,
                margin_mm,
                f"gaptrack BEEtags | list {list_name} | size {size_mm:g} mm (outer black"
                f" square) | page {k + 1}/{n_pages} | print at 100 % (actual size)",
            )
            for k in range(n_pages)
        )
        if suffix == ".pdf":
            with PdfPages(path, metadata={"Creator": "gaptrack", "CreationDate": None}) as pdf:
                for fig in figures:
                    pdf.savefig(fig)
        else:
            extra = {"dpi": dpi} if suffix == ".png" else {"metadata": {"Date": None}}
            for fig, file in zip(figures, files, strict=True):
                fig.savefig(file, format=suffix[1:], **extra)

    return SheetLayout(
        files=files,
        paper=paper,
        page_size_mm=(page_w, page_h),
        size_mm=size_mm,
        list_name=list_name,
        n_pages=n_pages,
        tags=tuple(placements),
    )


def _paper_size(paper: str) -> tuple[float, float]:
    if paper not in PAPER_SIZES_MM:
        raise ConfigError(
            f"unknown paper {paper!r}", hint=f"choose one of {', '.join(PAPER_SIZES_MM)}"
        )
    return PAPER_SIZES_MM[paper]


def _check_number(name: str, value: float, *, minimum: float) -> None:
    """Reject non-numbers, NaN, infinity and values below ``minimum``."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.number):
        raise ConfigError(f"{name} must be a number, got {value!r}")
    if not math.isfinite(value) or value < minimum:
        hint = f"{name} is at least {minimum:g}"
        if name == "size_mm":
            hint = f"tags smaller than {MIN_SIZE_MM:g} mm cannot be printed legibly"
        raise ConfigError(f"{name}={value!r} is out of range", hint=hint)


def _checked_ids(ids: Iterable[int], list_name: str) -> list[int]:
    """IDs as Python ints, checked to be integers, unique and in the code list."""
    try:
        tag_ids = [operator.index(i) for i in ids]
    except TypeError as err:
        raise ConfigError(f"tag IDs must be integers ({err})") from None
    if not tag_ids:
        raise ConfigError("no tag IDs to print")
    _reject_duplicates(tag_ids)
    allowed = set(code_list(list_name).tolist())
    bad = [i for i in tag_ids if i not in allowed]
    if bad:
        more = f" and {len(bad) - 20} more" if len(bad) > 20 else ""
        shown = ", ".join(map(str, bad[:20])) + more
        raise ConfigError(
            f"{len(bad)} ID(s) are not in the {list_name!r} code list: {shown}",
            hint=f"`gaptrack tags list --list {list_name}` prints the valid IDs",
        )
    return tag_ids


def _reject_duplicates(ids: list[int]) -> None:
    repeated = sorted(i for i, n in Counter(ids).items() if n > 1)
    if repeated:
        raise ConfigError(
            f"tag IDs given more than once: {', '.join(map(str, repeated[:20]))}",
            hint="every ID must be unique on the tracked animals; print a second sheet for spares",
        )


def _plan(
    ids: list[int],
    size: float,
    page: tuple[float, float],
    paper: str,
    margin: float,
    gap: float,
    cut: float,
    label_pt: float,
) -> tuple[list[PrintedTag], int]:
    """Grid of equal slots (cut box, then arrow column), filled row by row, page by page."""
    box = size + 2 * cut
    font_mm = label_pt * _MM_PER_INCH / _PT_PER_INCH
    label_w = max(len(str(i)) for i in ids) * _DIGIT_EM * font_mm
    slot_w = box + _ARROW_PAD_MM + max(_ARROW_LENGTH_MM, label_w)
    above = max(box / 2, _ARROW_WIDTH_MM / 2 + _LABEL_GAP_MM + 1.2 * font_mm)  # from tag centre
    slot_h = above + max(box / 2, _ARROW_WIDTH_MM / 2)
    avail_w = page[0] - 2 * margin
    avail_h = page[1] - 2 * margin - _FOOTER_MM
    eps = 1e-9
    n_cols = math.floor((avail_w + gap) / (slot_w + gap) + eps) if avail_w > 0 else 0
    n_rows = math.floor((avail_h + gap) / (slot_h + gap) + eps) if avail_h > 0 else 0
    if n_cols < 1 or n_rows < 1:
        raise ConfigError(
            f"tags of size_mm={size:g} do not fit on {paper} paper",
            hint=f"each tag with its cut margin, arrow and label needs {slot_w:.1f} x"
            f" {slot_h:.1f} mm; the printable area is {max(avail_w, 0):.1f} x"
            f" {max(avail_h, 0):.1f} mm (reduce size_mm, margin_mm or cut_margin_mm)",
        )
    per_page = n_cols * n_rows
    left = margin + (avail_w - (n_cols * slot_w + (n_cols - 1) * gap)) / 2
    placements = []
    for k, tag_id in enumerate(ids):
        row, col = divmod(k % per_page, n_cols)
        slot_x = left + col * (slot_w + gap)
        centre_y = margin + row * (slot_h + gap) + above
        arrow_x = slot_x + box + _ARROW_PAD_MM
        placements.append(
            PrintedTag(
                tag_id=tag_id,
                page=k // per_page,
                x_mm=slot_x + cut,
                y_mm=centre_y - size / 2,
                size_mm=size,
                arrow_mm=(
                    arrow_x,
                    centre_y - _ARROW_WIDTH_MM / 2,
                    arrow_x + _ARROW_LENGTH_MM,
                    centre_y + _ARROW_WIDTH_MM / 2,
                ),
            )
        )
    return placements, math.ceil(len(ids) / per_page)


def _draw_page(
    placements: list[PrintedTag],
    page: tuple[float, float],
    cut: float,
    label_pt: float,
    margin: float,
    footer: str,
) -> Figure:
    """One page: a figure of the paper size whose single axes maps data units to mm.

    The axes covers the whole figure, x from 0 to the page width, y from 0 at the top to
    the page height at the bottom.
    """
    fig = Figure(figsize=(page[0] / _MM_PER_INCH, page[1] / _MM_PER_INCH), facecolor="white")
    ax = fig.add_axes((0.0, 0.0, 1.0, 1.0))
    ax.set_xlim(0.0, page[0])
    ax.set_ylim(page[1], 0.0)
    ax.set_axis_off()
    cut_lw = _CUT_LINE_MM * _PT_PER_INCH / _MM_PER_INCH
    for t in placements:
        box = t.size_mm + 2 * cut
        ax.add_patch(
            Rectangle(
                (t.x_mm - cut, t.y_mm - cut),
                box,
                box,
                fill=False,
                edgecolor=_CUT_GREY,
                linewidth=cut_lw,
                snap=False,
            )
        )
        tag = PathPatch(
            _tag_path(t.tag_id, t.x_mm, t.y_mm, t.size_mm),
            facecolor="black",
            edgecolor="none",
            linewidth=0.0,
            snap=False,
        )
        tag.set_gid(f"tag-{t.tag_id}")
        ax.add_patch(tag)
        ax.add_patch(_arrow(t.arrow_mm))
        ax.text(
            t.arrow_mm[0],
            t.arrow_mm[1] - _LABEL_GAP_MM,
            str(t.tag_id),
            fontsize=label_pt,
            ha="left",
            va="bottom",
        )
    _draw_footer(ax, page, margin, footer)
    return fig


def _tag_path(tag_id: int, x: float, y: float, size: float) -> MplPath:
    """The black cells of one tag as a single compound path of row runs.

    One path filled with the nonzero rule is rasterised as one shape, so abutting black
    runs leave no antialiasing seam (separate rectangles would).
    """
    cells = tag_image(tag_id)
    xs = x + np.arange(TAG_CELLS + 1) * (size / TAG_CELLS)
    ys = y + np.arange(TAG_CELLS + 1) * (size / TAG_CELLS)
    verts: list[tuple[float, float]] = []
    for r, row in enumerate(cells):
        edges = np.diff(np.concatenate([[0], (row == 0).astype(np.int8), [0]]))
        starts, stops = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
        for start, stop in zip(starts, stops, strict=True):
            x0, x1, y0, y1 = xs[start], xs[stop], ys[r], ys[r + 1]
            verts += [(x0, y0), (x1, y0), (x1, y1), (x0, y1), (x0, y0)]
    codes = [MplPath.MOVETO, MplPath.LINETO, MplPath.LINETO, MplPath.LINETO, MplPath.CLOSEPOLY]
    return MplPath(verts, codes * (len(verts) // 5))


def _arrow(bbox: tuple[float, float, float, float]) -> Polygon:
    """Right-pointing arrow filling ``bbox`` (left, top, right, bottom)."""
    left, top, right, bottom = bbox
    mid = (top + bottom) / 2
    neck = right - _ARROW_HEAD_MM
    half = _ARROW_SHAFT_MM / 2
    verts = [
        (left, mid - half),
        (neck, mid - half),
        (neck, top),
        (right, mid),
        (neck, bottom),
        (neck, mid + half),
        (left, mid + half),
    ]
    return Polygon(verts, closed=True, facecolor="black", edgecolor="none", linewidth=0.0)


def _draw_footer(ax: Axes, page: tuple[float, float], margin: float, text: str) -> None:
    """Sheet description and a 50 mm scale bar in the reserved strip above the bottom margin."""
    base = page[1] - margin
    ax.text(margin, base, text, fontsize=_FOOTER_PT, ha="left", va="bottom", color="0.3")
    right = page[0] - margin
    ax.add_patch(
        Rectangle(
            (right - _SCALE_BAR_MM, base - 0.5),
            _SCALE_BAR_MM,
            0.5,
            facecolor="black",
            edgecolor="none",
            linewidth=0.0,
            snap=False,
        )
    )
    ax.text(
        right - _SCALE_BAR_MM / 2,
        base - 1.0,
        f"{_SCALE_BAR_MM:g} mm",
        fontsize=_FOOTER_PT,
        ha="center",
        va="bottom",
        color="0.3",
    )
