"""Shared by the diagnostic scripts: an object's template from a folder of ``posematcher evaluate`` templates when it
was built with these weights and rolls, else built here."""
from __future__ import annotations

from pathlib import Path


def cached_template(templates: str | Path | None, ref, obj_id: int, model, weights_id: str, rotations: list[float]):
    """``templates/obj_<id>.safetensors`` when its weights id and rotations match, else a template built from the
    reference split ``ref`` (a :class:`posematcher.data.bop.BopDataset`) with ``model``."""
    from posematcher.pose import ReferenceViews, Template, build_template

    tp = Path(templates) / f"obj_{obj_id:06d}.safetensors" if templates else None
    tpl = Template.load(tp) if tp is not None and tp.is_file() else None
    if tpl is None or tpl.weights_id != weights_id or [float(r) for r in tpl.rotations] != list(rotations):
        tpl = build_template(ReferenceViews.from_bop(ref, obj_id, "train"), model=model, weights_id=weights_id,
                             rotations=list(rotations))
    return tpl
