"""The NAVSIM / OpenScene input format, read: the data root's layout, log pickles as typed frames
(``navsim_io.logs``), the camera channels, camera images (``navsim_io.images``) and the typed errors of bad
input (``navsim_io.errors``).

Imports ``cache`` (the sample contract) and ``wamcore`` only. The cache build (``pipeline``) and the NAVSIM
agent (``navsim_agent``) read logs through it; the synthetic world (``demoworld``) writes the format it reads.
"""
