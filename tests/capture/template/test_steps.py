"""The builder's step switches (``RefineConfig.limb_prior`` / ``hem_closing`` /
``photo_consistency``, ``TemplateConfig.use_colmap`` / ``fit_remeshed``) and
``bench/bench_template.py --steps``, which sets them for the ablation table of
docs/character-builder.md."""

from __future__ import annotations

import argparse

import pytest

from bench.bench_template import STEPS, parse_steps, template_config


def test_parse_steps_keeps_the_build_order():
    assert parse_steps("all") == STEPS
    assert parse_steps("none") == ()
    assert parse_steps("fit, limbs") == ("limbs", "fit")
    with pytest.raises(argparse.ArgumentTypeError, match="unknown step holes.*limbs, hems"):
        parse_steps("limbs,holes")


@pytest.mark.parametrize("step, field", [
    ("limbs", "refine.limb_prior"), ("hems", "refine.hem_closing"),
    ("photo", "refine.photo_consistency"), ("sparse", "use_colmap"), ("fit", "fit_remeshed")])
def test_each_step_switches_one_setting(step, field):
    def get(cfg):
        obj = cfg
        for part in field.split("."):
            obj = getattr(obj, part)
        return obj

    from capture.template.cli import TemplateConfig

    assert get(TemplateConfig()) is True  # every step is on in a normal build
    assert get(template_config(STEPS)) is True
    assert get(template_config(tuple(s for s in STEPS if s != step))) is False
    assert get(template_config((step,))) is True
    others = [f for s, f in [("limbs", "refine.limb_prior"), ("hems", "refine.hem_closing"),
                             ("photo", "refine.photo_consistency"), ("sparse", "use_colmap"),
                             ("fit", "fit_remeshed")] if s != step]
    only = template_config((step,))
    for other in others:
        obj = only
        for part in other.split("."):
            obj = getattr(obj, part)
        assert obj is False, other


def test_switched_off_steps_do_not_run(tpose_small, built_small, tmp_path):
    """With every step off the refinement moves no vertex of the hull; the default build of
    the same set (``built_small``) moves them (the limb prior alone moves thousands)."""
    from dataclasses import replace

    from capture.template.cli import build_template

    default, _ = built_small
    assert default.refine["n_limb"] > 0 and default.refine["mean_offset_mm"] > 0
    gt = tpose_small / "ground_truth"
    cfg = replace(template_config(()), n_vertices=2500, graph_nodes=200, texture_px=512,
                  report=False)
    report = build_template(tpose_small, gt / "calibration.yaml", tmp_path / "S",
                            masks_dir=gt / "masks", keypoints=gt / "landmarks2d.npz",
                            labels=gt / "subject", config=cfg)
    assert report.refine["n_limb"] == report.refine["n_hem"] == 0
    assert report.refine["n_photo_accepted"] == report.refine["n_sparse"] == 0
    assert report.refine["mean_offset_mm"] == 0.0
