"""``studio eval``: the paper's metrics and tables (docs/evaluation.md)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from rig.errors import ConfigError


def evaluate(
    results: Annotated[list[Path], typer.Argument(help="Result folders (`studio infer`, "
                                                  "`studio track`).", show_default=False)],
    truth: Annotated[Path, typer.Option("--truth", help="motion.npz of the true poses, or a "
                                        "folder with it, masks/ and calibration.yaml (the "
                                        "simulator's ground_truth).", show_default=False)],
    output: Annotated[Path | None, typer.Option("-o", "--output", help="Folder for "
                                                "tables.md and metrics.json.")] = None,
    label: Annotated[list[str] | None, typer.Option("--label", help="Row name of each result "
                                                    "(in order; default: folder names).")]
    = None,
    pose_every: Annotated[int, typer.Option("--pose-every", help="Every n-th frame for the "
                                            "pose metrics (paper: 10).")] = 10,
    iou_every: Annotated[int, typer.Option("--iou-every", help="Every n-th frame for the IoU "
                                           "metrics (paper: 100).")] = 100,
    raw_bones: Annotated[bool, typer.Option("--raw-bones", help="Score the predicted joints "
                                            "as they are, without rescaling the bones to the "
                                            "true lengths (the paper rescales).")] = False,
) -> None:
    """Score results against a truth with the paper's metrics: GLE, 3DPCK, AUC, MPJPE (Tab. 1)
    and AMVIoU, RVIoU, SVIoU (Tab. 2), printed as the paper's tables; only scoring reads the
    truth."""
    from deepcap.evaluate.run import evaluate as score
    from deepcap.evaluate.run import read_prediction, read_truth, tables_markdown
    from rig.fileio import atomic_write_text

    labels = list(label or [])
    if labels and len(labels) != len(results):
        raise ConfigError(f"--label given {len(labels)} times for {len(results)} results")
    t = read_truth(truth)
    preds = [read_prediction(r, labels[i] if labels else None) for i, r in enumerate(results)]
    for p in preds:
        if not p.calibrated:
            typer.echo(f"note: {p.label} was inferred with a guessed camera (no calibration): "
                       f"its GLE, 3DPCK, AUC and IoU compare that camera's frame with the "
                       f"truth's world; only MPJPE (Procrustes-aligned) is frame-free", err=True)
    rows = [score(p, t, pose_every, iou_every, rescale=not raw_bones) for p in preds]
    md = tables_markdown(rows)
    typer.echo(md)
    if output is not None:
        output.mkdir(parents=True, exist_ok=True)
        atomic_write_text(output / "tables.md", md)

        def finite(v):  # strict JSON: NaN (a metric with no frame) is null
            return None if isinstance(v, float) and v != v else v

        clean = [{k: finite(v) for k, v in r.items()} for r in rows]
        atomic_write_text(output / "metrics.json", json.dumps(
            {"truth": str(truth), "results": clean}, indent=1, allow_nan=False) + "\n")
        typer.echo(f"wrote {output / 'tables.md'} and {output / 'metrics.json'}")
