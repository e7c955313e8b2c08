"""Geometry teachers (``pipeline.teachers.base``: the interface and registry; one module per teacher) and
``NO_TEACHER``: ``wam-cache build --teacher none`` loads and runs no teacher and stores no features.

Import-light on purpose (no torch): the build's config checks the teacher name against ``NO_TEACHER``.
"""

from __future__ import annotations

NO_TEACHER = "none"
"""The teacher name of a build without a teacher: its cache holds crops, calibration, ego status, targets and
the index but no features, for evaluation and prediction (which never read teacher features: they are only
the target of the training loss L_align)."""

