"""The paper's experiments: prediction tables (1, 2, 5; Fig. 5) and closed-loop tables and figures."""

# The control models: the arrays trained for H_p = 10, in checkpoints/<zoo name>_hp10.
CONTROL_SUFFIX = "_hp10"
# The Monte-Carlo section of REPORT.md lies between these lines (replaced on every study run).
REPORT_MARKERS = ("<!-- monte-carlo -->", "<!-- /monte-carlo -->")
