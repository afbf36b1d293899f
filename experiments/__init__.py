"""The paper's ablations at CPU scale: the rows (ablations.py) and the runner and report
(runner.py) behind bin/ablate.py and bin/report.py. Not part of the installed package."""
