"""Is it the rule or the model? The geometry studies on the oracle scorer (issue 15).

Three commands, each resumable (one JSON file per finished cell, :func:`ldmg.harness.cells.
run_cells`) and runnable on the local or the Ray executor:

- ``ldmg study sensitivity``: arrival rate of every rule when the oracle's
  obstacle normals are rotated by a known angle and its distances multiplied by log-normal
  noise (:class:`ldmg.perturb.PerturbedScorer`), with the two figures.
- ``ldmg study angles``: the angle between each learned scorer's
  obstacle normals and the oracle's on the same noisy chunks, along real rollouts.
- ``ldmg study scale``: each rule's best guidance scale per scorer on
  validation layouts, then evaluated on Cube Blockade and Diagonal beside s = 1.

:mod:`~ldmg.studies.sensitivity.cells` holds what they share: the cell spec, the scorers built
from it, and the cell runner. See docs/sensitivity.md.
"""
