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

__all__ = [
    "LIST_NAMES",
    "Codebook",
    "Decoded",
    "code_list",
    "encode",
    "printed_code",
    "tag_image",
]
