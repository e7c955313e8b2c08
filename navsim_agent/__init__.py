"""Latent-WAM as a NAVSIM agent (``LatentWAMAgent``) and the AgentInput of a token built from raw logs.

This package sits above ``cache`` (the preprocessing that cuts a cache's crops), ``navsim_io`` (the NAVSIM log
reader) and ``latentwam`` (the trained model); it imports nothing of the cache build (``pipeline``).
docs/navsim_eval.md says how to score a checkpoint with navsim's ``run_pdm_score``.
"""
