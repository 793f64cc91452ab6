"""Session statistics, figures and exported tables (paper section 2.6)."""

from gaptrack.stats.comparisons import Comparison, paper_comparisons
from gaptrack.stats.overrides import apply_overrides, read_overrides
from gaptrack.stats.summary import (
    load_session,
    logistic_regression,
    traversal_by_gap,
    wilson_interval,
)

__all__ = ["Comparison", "apply_overrides", "load_session", "logistic_regression",
           "paper_comparisons", "read_overrides", "traversal_by_gap", "wilson_interval"]
