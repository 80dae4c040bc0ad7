"""CubeTouch demonstrations: the scripted expert, the protocols, the demo schedules, collection
(``ldmg cubes collect``, one module per backend over :mod:`ldmg.harness.shards`) and the store.
"""
