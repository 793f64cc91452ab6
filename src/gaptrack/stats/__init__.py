"""Session statistics, figures and exported tables (paper section 2.6)."""

from gaptrack.stats.summary import (
    load_session,
    logistic_regression,
    traversal_by_gap,
    wilson_interval,
)

__all__ = ["load_session", "logistic_regression", "traversal_by_gap", "wilson_interval"]
