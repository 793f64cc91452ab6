"""Hazards of real high-speed footage that the synthetic studio can render.

Lab footage differs from the studio's clean frames in ways that matter to a tag
detector: tags are cut at their black border and glued on dark bodies (no white quiet
zone), exposures are short and dim, the depth of field is shallow, laminated tags glint,
antennae and legs sweep over the tag, and the videos are exported to H.264 at a bitrate
far below the raw sensor's. :class:`Hazards` holds one choice of each, in one place;
:meth:`Hazards.none` is the clean studio, :meth:`Hazards.realistic` the paper's case.
docs/studio.md ("Hazards") explains each and its defaults.
"""

from __future__ import annotations

import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, fields, replace
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from gaptrack.errors import ConfigError, InputError


@dataclass(frozen=True)
class Hazards:
    """Departures of a render from the clean studio (SI units, grey levels on 8 bits).

    Attributes
    ----------
    tag_margin_cells : int
        White cells printed around a body tag's black border; 0 is a tag cut at its
        border, whose black ring touches the body.
    body_albedo : float or None
        Albedo of the body box (cockroach cuticle: 0.05-0.2); None keeps the preset's.
    white_level : float or None
        Exposure: the grey level (8-bit scale) at which paper white lying flat under the
        lamps records at the image centre (high-speed lab footage: 60-110); None keeps the
        render settings' gain.
    blur_sigma_px : float
        Defocus: standard deviation (px) of a Gaussian blur of the radiance.
    specular : float
        Peak of a Blinn-Phong highlight on the body tag (a laminated tag glinting), as a
        multiple of paper white's albedo; 0 is a matte tag. At 1 a white cell under the
        spot doubles; with a dim exposure about 2 saturates it.
    shininess : float
        Blinn exponent of the highlight (the spot's sharpness).
    bend_deg : float
        Normal tilt at the tag's edges, as if it were glued on a domed back, so the
        highlight covers part of the tag (shading only; the tag stays planar).
    antenna : bool
        A thin dark bar (an antenna or a leg) hinged at the head just above the tag
        plane, swinging with the stride across the front of the tag: some frames show
        the tag clear, others crossed.
    crf : int
        H.264 constant rate factor of the studio's videos (0-51, lower is better):
        18 is visually lossless; 28 is the heavy compression of high-speed footage
        exported to H.264 for storage (soft texture, blocking, frozen noise).
    """

    tag_margin_cells: int = 1
    body_albedo: float | None = None
    white_level: float | None = None
    blur_sigma_px: float = 0.0
    specular: float = 0.0
    shininess: float = 150.0
    bend_deg: float = 20.0
    antenna: bool = False
    crf: int = 18

    def __post_init__(self) -> None:
        if int(self.tag_margin_cells) != self.tag_margin_cells or self.tag_margin_cells < 0:
            raise ConfigError(f"hazards: tag_margin_cells must be an integer >= 0, "
                              f"got {self.tag_margin_cells}")
        if self.body_albedo is not None and not 0.0 <= self.body_albedo <= 1.0:
            raise ConfigError(f"hazards: body_albedo must be in [0, 1], got {self.body_albedo}")
        if self.white_level is not None and not 0.0 < self.white_level <= 255.0:
            raise ConfigError(f"hazards: white_level must be in (0, 255], got {self.white_level}")
        checks = (("blur_sigma_px", self.blur_sigma_px >= 0.0),
                  ("specular", self.specular >= 0.0), ("shininess", self.shininess > 0.0),
                  ("bend_deg", 0.0 <= self.bend_deg < 80.0))
        for name, ok in checks:
            if not (ok and np.isfinite(getattr(self, name))):
                raise ConfigError(f"hazards: {name} out of range, got {getattr(self, name)}")
        if int(self.crf) != self.crf or not 0 <= self.crf <= 51:
            raise ConfigError(f"hazards: crf must be an integer in 0..51, got {self.crf}")

    @classmethod
    def none(cls) -> Hazards:
        """The clean studio: white-margined tag, the preset's body, no blur, gloss or antenna."""
        return cls()

    @classmethod
    def realistic(cls) -> Hazards:
        """The paper's footage: a cut tag on a dark body, dim, soft, glinting, crossed, H.264."""
        return cls(tag_margin_cells=0, body_albedo=0.1, white_level=85.0, blur_sigma_px=1.0,
                   specular=0.5, antenna=True, crf=28)

    @classmethod
    def named(cls, name: str) -> Hazards:
        """``none`` or ``realistic``."""
        makers = {"none": cls.none, "realistic": cls.realistic}
        if name not in makers:
            raise ConfigError(f"unknown hazards {name!r}", hint="choose none or realistic")
        return makers[name]()

    def override(self, **changes: object) -> Hazards:
        """A copy with the given fields changed; a None value leaves its field as it is."""
        names = {f.name for f in fields(self)}
        unknown = sorted(set(changes) - names)
        if unknown:
            raise ConfigError(f"hazards: unknown field {unknown[0]!r}")
        return replace(self, **{k: v for k, v in changes.items() if v is not None})

    def gain(self, white_radiance: float, default: float) -> float:
        """Exposure gain recording radiance ``white_radiance`` at ``white_level``.

        ``default`` is returned when ``white_level`` is None.
        """
        if self.white_level is None:
            return default
        return self.white_level / (255.0 * white_radiance)

    def to_toml(self) -> str:
        """The ``[hazards]`` table of these hazards (None fields left out)."""
        lines = ["[hazards]"]
        for f in fields(self):
            value = getattr(self, f.name)
            if value is not None:
                text = str(value).lower() if isinstance(value, bool) else repr(value)
                lines.append(f"{f.name} = {text}")
        return "\n".join(lines) + "\n"


def h264_roundtrip(frames: Sequence[NDArray[np.uint8]], *, crf: int = 28,
                   fps: float = 500.0) -> list[NDArray[np.uint8]]:
    """Encode grey frames as one H.264 clip and decode them again (compression artefacts).

    The clip is written by :class:`gaptrack.io.media.VideoWriter` (the studio's encoder,
    yuv420p, ``crf``) to a temporary file and decoded back to the frames' full 0-255
    grey range, so compression is all that changes. The first frame is coded as a
    keyframe; later ones predict from earlier ones, as in a video. (The pipeline's video
    reader hands over the stored 16-235 luma instead, a linear map of these levels.)

    Raises
    ------
    InputError
        If the frames are not uint8 2-D arrays of one shape with even sides (yuv420p).
    """
    import av

    from gaptrack.io.media import VideoWriter

    if not frames:
        return []
    shape = frames[0].shape
    if any(f.dtype != np.uint8 or f.shape != shape for f in frames) or len(shape) != 2:
        raise InputError("H.264 round trip: frames must be uint8 grey images of one shape")
    if shape[0] % 2 or shape[1] % 2:
        raise InputError(f"H.264 round trip: frame sides must be even, got {shape}")
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "clip.mp4"
        with VideoWriter(path, fps, (shape[1], shape[0]), crf=crf) as writer:
            for frame in frames:
                writer.write(np.ascontiguousarray(frame))
        with av.open(str(path)) as container:
            return [f.to_ndarray(format="gray") for f in container.decode(video=0)]
