"""The paper's experiments: prediction tables (1, 2, 5; Fig. 5) and closed-loop tables and figures."""

from hcdrnn.control.registry import CONTROL_SUFFIX  # the control models' checkpoint suffix, re-exported

# The Monte-Carlo section of REPORT.md lies between these lines (replaced on every study run).
REPORT_MARKERS = ("<!-- monte-carlo -->", "<!-- /monte-carlo -->")

__all__ = ["CONTROL_SUFFIX", "REPORT_MARKERS"]
