"""CubeTouch training: the policy and classifier recipes (``recipes``) and their command
(``train``: ``ldmg cubes train``), the latent path's phi and h_theta (``latent*``), the
LeRobot policy (``lerobot``) and the training report (``report``).
"""
