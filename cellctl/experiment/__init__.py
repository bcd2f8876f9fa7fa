"""``cellctl experiment``: the paper's comparison (safety-only baseline vs. predictor + dialogue) in simulation.

See docs/experiment.md. :mod:`~cellctl.experiment.cell` is one run, :mod:`~cellctl.experiment.runner`
the experiment, :mod:`~cellctl.experiment.stats` the ANOVA, :mod:`~cellctl.experiment.report` the outputs.
"""
