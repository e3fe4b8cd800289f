"""Features without a simulator: Matterport skyboxes -> views and depth -> image encoders -> an
observation store.

``skybox``: the files and the cube-face conventions (numpy); ``render``: perspective views and
depth grids resampled from the faces under ``jax.jit``.
"""
