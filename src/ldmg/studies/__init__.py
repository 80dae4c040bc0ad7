"""Studies: measurements that answer one question each, built on the library, the harness and
the benchmarks (each a command under ``ldmg study``): the geometry studies on the oracle scorer
(:mod:`~ldmg.studies.sensitivity`), the latent study (:mod:`~ldmg.studies.latent`), the ideal
denoiser under same-k repeats (:mod:`~ldmg.studies.same_k`) and the CALVIN studies
(:mod:`~ldmg.studies.calvin`).
"""
