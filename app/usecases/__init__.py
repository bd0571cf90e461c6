"""The thesis's use-case study: headless runs of the simulated cell, run files, the three
use-cases and their report.

Nothing is imported here: the server imports `headless` and `runfile` without pulling in training
(torch) or plotting."""
