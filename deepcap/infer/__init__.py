"""Deploying a subject model: monocular capture from a video, an image folder or one camera of a
session (``studio infer``), the in-the-wild fine-tuning of paper Sec. 3.4 (``studio finetune``)
and the result format (docs/inference.md)."""
