"""Stage 1: BEEtag codebook, printable sheets and detection."""

from gaptrack.tags.codebook import (
    LIST_NAMES,
    Codebook,
    Decoded,
    code_list,
    encode,
    printed_code,
    tag_image,
)
from gaptrack.tags.detect import Detection, detect
from gaptrack.tags.track import track

__all__ = [
    "LIST_NAMES",
    "Codebook",
    "Decoded",
    "Detection",
    "code_list",
    "detect",
    "encode",
    "printed_code",
    "tag_image",
    "track",
]
