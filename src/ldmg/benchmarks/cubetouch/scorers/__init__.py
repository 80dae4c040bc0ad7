"""CubeTouch's scorers beside the library's classifier: the oracle (exact scene geometry,
:mod:`~ldmg.benchmarks.cubetouch.scorers.oracle`) and the latent-dynamics path
(:mod:`~ldmg.benchmarks.cubetouch.scorers.latent`).
"""
