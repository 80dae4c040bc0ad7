"""Integrations with other robot-learning stacks (each needs its own extra): LeRobot
(:mod:`~ldmg.integrations.lerobot`).
"""
