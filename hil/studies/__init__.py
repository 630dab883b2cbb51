"""Studies: runs made of runs, each with a report: timing jitter beside cyclictest, soaks,
fault campaigns, sweeps (sweep.py, sweep_report.py; on an executor, executors.py; see
DESIGN.md's next shape)."""
