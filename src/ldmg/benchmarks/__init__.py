"""The benchmarks, one package each with role subpackages (``sim``, ``data``, ``scorers``,
``training``, ``evaluation``, ``figures``): CubeTouch (:mod:`~ldmg.benchmarks.cubetouch`, the
``bench`` extra) and CALVIN table D (:mod:`~ldmg.benchmarks.calvin`, the ``calvin`` extra).
"""
