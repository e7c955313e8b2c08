"""WorldMirror's model id and licence, as every cache made with its features records them: here, without torch,
for the teacher (``pipeline.teachers.worldmirror``) and for ``wam-cache import-release``, which records them for
a release cache's features and never loads the model."""

from __future__ import annotations

SOURCE = "tencent/HunyuanWorld-Mirror"
LICENSE_NAME = "Tencent HunyuanWorld-Mirror Community License Agreement"
LICENSE_NOTICE = (
    "excludes the EU, the UK and South Korea, and counts a model distilled from WorldMirror's outputs as a "
    "Model Derivative (§1(g), §5(b)): check its terms before training or distributing a student"
)
