"""CALVIN table D on pybullet: the scene (two geometry sources), the gymnasium env, the static
camera renderer, scripted skills and task success (``tasks``).
"""
