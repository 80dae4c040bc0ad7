"""The CALVIN multi-objective evaluation (Table II, Fig. 3): the batch env and one cell
(``rollout``), and ``ldmg calvin eval|reproduce`` (``evaluate``).
"""
