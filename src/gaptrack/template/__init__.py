"""The paper's gap-traversal template: a rigid body falling at the gap edge (section 3.3)."""

from gaptrack.template.model import (
    PRESETS,
    TemplateBody,
    TemplateResult,
    max_gap,
    simulate,
)
from gaptrack.template.sweep import SweepResult, case_summary, froude_grid, plot_sweep

__all__ = ["PRESETS", "SweepResult", "TemplateBody", "TemplateResult", "case_summary",
           "froude_grid", "max_gap", "plot_sweep", "simulate"]
