"""The commands and what they share: ``hel-train``, ``hel-sweep``, ``hel-report``, ``hel-plan``,
``hel-check-options``; run files, the pre-flight checks, and the analysis of runs (loading,
statistics, Table 1, figures) with the comparisons against the oracle.

May import everything below it; nothing in the package imports it.
"""
