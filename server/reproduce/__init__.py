"""`rcm-console reproduce`: the paper's experiments (Fig. 4-7, Table I) on the twin.

experiments.py defines the run grid, runs it over the cores and aggregates the runs
into one JSON-ready results object; claims.py holds the paper's published numbers and
checks the twin's results against its claims; figures.py draws the figures and
report.py writes table1.csv and report.md, all from the results object alone.
"""
