"""Latent-WAM as a NAVSIM agent (``LatentWAMAgent``) and the AgentInput of a token built from raw logs.

This package sits above ``pipeline`` (the cache build's image preprocessing and NAVSIM log reader) and
``latentwam`` (the trained model), which never import each other. docs/navsim_eval.md says how to score a
checkpoint with navsim's ``run_pdm_score``.
"""
