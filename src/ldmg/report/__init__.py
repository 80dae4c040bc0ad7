"""The docs' generated pages: the report (``ldmg report build``, from ``results/`` only) and
the CLI reference (``ldmg report cli``, from the command tree's own ``--help``)."""
