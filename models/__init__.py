"""MonoPair model: the head layout (single source of truth), geometry, targets and decoding.

Only the torch-free modules are imported here; ``network``, ``losses``, ``train`` and
``export`` import torch and are loaded explicitly by the training tools.
"""
