"""The CubeTouch simulation: scene constants, the gymnasium env (pymunk), the batched vector
backend, layouts and the offscreen renderer.
"""
