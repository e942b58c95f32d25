"""Training of the MegaPose networks: synthetic data (``synthetic/``), later the refiner and coarse trainers.

``synthetic`` writes BOP-format scenes of physically dropped, procedurally textured objects that are
never the evaluation objects (see :mod:`megapose_core.training.synthetic`).
"""
