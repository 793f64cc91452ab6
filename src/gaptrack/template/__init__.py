"""The paper's gap-traversal template: a rigid body falling at the gap edge (section 3.3)."""

from gaptrack.template.model import (
    PRESETS,
    TemplateBody,
    TemplateResult,
    max_gap,
    simulate,
)

__all__ = ["PRESETS", "TemplateBody", "TemplateResult", "max_gap", "simulate"]
