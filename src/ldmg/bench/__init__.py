"""Speed measurements, each a command under ``ldmg bench``: the guidance rules and one guided
DDIM step (``rules``), batched rollouts against one at a time (``rollouts``), the oracle scorer
(``oracle``), rendering the latent cache (``render``) and the two CubeTouch backends
(``backends``)."""
